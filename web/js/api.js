// REST client for the lidarspace v1 contract (shared/API.md). Same origin, so
// every URL is relative; the read token goes in the Authorization header.

/** An HTTP answer that was not 2xx, carrying the RFC 9457 problem if any. */
export class ApiError extends Error {
  constructor(status, title, detail, path, errors = []) {
    super(`${status} ${title}${detail ? `: ${detail}` : ''} (${path})`);
    this.name = 'ApiError';
    /** HTTP status code, or 0 when the request never got an answer. */
    this.status = status;
    /** The request path, for the status line. */
    this.path = path;
    /** The problem's invalid fields (`pointer`, `detail`), for a 422. */
    this.errors = errors;
  }
}

/** Longest a single REST request may take before it is abandoned, milliseconds. */
const REQUEST_TIMEOUT_MS = 15000;

/** Most pages followed for one tracks listing, against a server that never ends it. */
const MAX_TRACK_PAGES = 10000;

export class Api {
  /** @param {() => string} token returns the current read token */
  constructor(token) {
    this.token = token;
  }

  /** `token` overrides the read token (the admin's, for changes). */
  async request(method, path, body, token = this.token()) {
    const headers = { Accept: 'application/json' };
    if (token) headers.Authorization = `Bearer ${token}`;
    if (body !== undefined) headers['Content-Type'] = 'application/json';
    const abort = new AbortController();
    const timer = setTimeout(() => abort.abort(), REQUEST_TIMEOUT_MS);
    let response;
    try {
      response = await fetch(path, {
        method,
        headers,
        body: body === undefined ? undefined : JSON.stringify(body),
        signal: abort.signal,
        cache: 'no-store',
      });
    } catch (err) {
      throw new ApiError(0, 'network error', err && err.message ? err.message : String(err), path);
    } finally {
      clearTimeout(timer);
    }
    const text = await response.text();
    let json = null;
    if (text) {
      try {
        json = JSON.parse(text);
      } catch {
        json = null;
      }
    }
    if (!response.ok) {
      const title = (json && typeof json.title === 'string' && json.title) || response.statusText || 'error';
      const detail = json && typeof json.detail === 'string' ? json.detail : '';
      throw new ApiError(response.status, title, detail, path, fieldErrors(json));
    }
    return json;
  }

  get(path) {
    return this.request('GET', path);
  }

  /** `GET /api/v1/rooms` → Room[] */
  async rooms() {
    return listOf(await this.get('/api/v1/rooms'), 'rooms');
  }

  /** `GET /api/v1/rooms/{id}` → Room */
  room(roomId) {
    return this.get(`/api/v1/rooms/${encodeURIComponent(roomId)}`);
  }

  /** `GET /api/v1/rooms/{id}/sensors` → Sensor[] each with `sensor_id`. */
  async sensors(roomId) {
    return normalizeSensors(await this.get(`/api/v1/rooms/${encodeURIComponent(roomId)}/sensors`));
  }

  /** `GET /api/v1/rooms/{id}/sessions` → Session[], newest first. */
  async sessions(roomId) {
    const sessions = listOf(await this.get(`/api/v1/rooms/${encodeURIComponent(roomId)}/sessions`), 'sessions');
    return sortNewestFirst(sessions, 'opened_at');
  }

  /** `GET /api/v1/rooms/{id}/calibrations` → Calibration[], newest first. */
  async calibrations(roomId) {
    const list = listOf(await this.get(`/api/v1/rooms/${encodeURIComponent(roomId)}/calibrations`), 'calibrations');
    return sortNewestFirst(list, 'created_at');
  }

  /** `GET /api/v1/sessions/{id}/map` → {stamp, method, segments} */
  map(sessionId) {
    return this.get(`/api/v1/sessions/${encodeURIComponent(sessionId)}/map`);
  }

  /** Every track of a session, following `next_cursor` until it is null. */
  async tracks(sessionId, onPage) {
    const base = `/api/v1/sessions/${encodeURIComponent(sessionId)}/tracks`;
    const tracks = [];
    let cursor = null;
    const seen = new Set();
    for (let page = 0; page < MAX_TRACK_PAGES; page++) {
      const path = cursor === null ? base : `${base}?cursor=${encodeURIComponent(cursor)}`;
      const answer = await this.get(path);
      for (const track of listOf(answer, 'tracks')) tracks.push(track);
      if (onPage) onPage(tracks.length);
      const next = answer && typeof answer.next_cursor === 'string' ? answer.next_cursor : null;
      if (next === null || seen.has(next)) break;
      seen.add(next);
      cursor = next;
    }
    return tracks;
  }

  /** `GET /api/v1/rooms/{id}/zones` → Zone[] (the current definitions). */
  async zones(roomId) {
    return listOf(await this.get(`/api/v1/rooms/${encodeURIComponent(roomId)}/zones`), 'zones');
  }

  /** `POST /api/v1/rooms/{id}/zones` with an admin token → Zone */
  createZone(roomId, body, adminToken) {
    return this.request('POST', `/api/v1/rooms/${encodeURIComponent(roomId)}/zones`, body, adminToken);
  }

  /** `PUT /api/v1/rooms/{id}/zones/{zone_id}` with an admin token → Zone (its next version) */
  updateZone(roomId, zoneId, body, adminToken) {
    return this.request('PUT', `/api/v1/rooms/${encodeURIComponent(roomId)}/zones/${encodeURIComponent(zoneId)}`, body, adminToken);
  }

  /** `GET /api/v1/rooms/{id}/zones/{zone_id}/stats?bucket=&from=&to=` → {zone_id, bucket_s, buckets} */
  zoneStats(roomId, zoneId, bucket, from, to) {
    const query = new URLSearchParams({ bucket });
    if (Number.isFinite(from)) query.set('from', String(from));
    if (Number.isFinite(to)) query.set('to', String(to));
    return this.get(`/api/v1/rooms/${encodeURIComponent(roomId)}/zones/${encodeURIComponent(zoneId)}/stats?${query}`);
  }

  /**
   * One page of a session's zone events, `GET /api/v1/sessions/{id}/events`
   * (`types`: comma-separated, `zone`: an id, `limit`, `cursor`) → {events, next_cursor}
   */
  eventsPage(sessionId, { types = '', zone = null, limit = 100, cursor = null } = {}) {
    const query = new URLSearchParams({ limit: String(limit) });
    if (types) query.set('type', types);
    if (zone !== null && zone !== undefined && zone !== '') query.set('zone', String(zone));
    if (cursor) query.set('cursor', cursor);
    return this.get(`/api/v1/sessions/${encodeURIComponent(sessionId)}/events?${query}`);
  }

  /**
   * Every event of a session that matches, following `next_cursor`, at most
   * `maxPages` pages; `complete` is false when the cap cut it short.
   */
  async allEvents(sessionId, filter, maxPages) {
    const events = [];
    let cursor = null;
    for (let page = 0; page < maxPages; page++) {
      const answer = await this.eventsPage(sessionId, { ...filter, cursor });
      for (const e of listOf(answer, 'events')) events.push(e);
      cursor = answer && typeof answer.next_cursor === 'string' ? answer.next_cursor : null;
      if (cursor === null) return { events, complete: true };
    }
    return { events, complete: false };
  }

  /** `DELETE /api/v1/rooms/{id}/zones/{zone_id}` with an admin token. */
  deleteZone(roomId, zoneId, adminToken) {
    return this.request('DELETE', `/api/v1/rooms/${encodeURIComponent(roomId)}/zones/${encodeURIComponent(zoneId)}`, undefined, adminToken);
  }

  /** `POST /api/v1/live-tickets` → {ticket, expires_at} */
  liveTicket(roomId) {
    return this.request('POST', '/api/v1/live-tickets', { room_id: roomId });
  }
}

/** The `errors` of a problem+json answer, each with a string `pointer` and `detail`. */
export function fieldErrors(problem) {
  if (!problem || !Array.isArray(problem.errors)) return [];
  return problem.errors
    .filter((e) => e && typeof e.pointer === 'string')
    .map((e) => ({ pointer: e.pointer, detail: typeof e.detail === 'string' ? e.detail : '' }));
}

/** The array in `answer[key]`, or `answer` itself when the server sends a bare array. */
export function listOf(answer, key) {
  if (Array.isArray(answer)) return answer;
  if (answer && Array.isArray(answer[key])) return answer[key];
  return [];
}

/**
 * Sensors as an array, each with `sensor_id`, whether the server lists them as
 * an array, as `{sensors: [...]}`, or as an object keyed by sensor id.
 */
export function normalizeSensors(answer) {
  let raw = answer;
  if (raw && !Array.isArray(raw) && raw.sensors !== undefined) raw = raw.sensors;
  const out = [];
  if (Array.isArray(raw)) {
    for (const s of raw) {
      if (!s || typeof s !== 'object') continue;
      const id = s.sensor_id ?? s.id ?? s.name;
      out.push({ ...s, sensor_id: id === undefined ? `sensor-${out.length}` : String(id) });
    }
  } else if (raw && typeof raw === 'object') {
    for (const [id, s] of Object.entries(raw)) {
      if (s && typeof s === 'object') out.push({ ...s, sensor_id: String(s.sensor_id ?? id) });
    }
  }
  return out;
}

function sortNewestFirst(list, field) {
  // The server already sends newest first; sorting keeps that order when the
  // field is missing (stable sort, equal keys).
  const key = (item) => {
    const v = item ? item[field] : undefined;
    if (typeof v === 'number') return v;
    const parsed = typeof v === 'string' ? Date.parse(v) : NaN;
    return Number.isFinite(parsed) ? parsed / 1000 : -Infinity;
  };
  return list.slice().sort((a, b) => {
    const ka = key(a);
    const kb = key(b);
    if (ka === kb) return 0;
    return kb > ka ? 1 : -1;
  });
}
