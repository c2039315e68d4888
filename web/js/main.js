// The lidarspace viewer: wires the REST client, the live stream, playback and
// the canvas together, and exposes its state as `window.lidarspace` for tests.

import { Api, normalizeSensors } from './api.js';
import { LiveConnection } from './live.js';
import { Camera } from './view.js';
import { drawScene, trackColour } from './render.js';
import { prepareTracks, peopleAt } from './playback.js';
import { occupancy, heatmapImage } from './heatmap.js';
import { addDraftPoint, draftBody, editDraft, fieldOfPointer, moveDraftPoint, newDraft, vertexAt, zoneLabel } from './zones.js';
import { drawOccupancyChart, occupancySeries, ZONE_COLOURS } from './chart.js';

/** sessionStorage keys. */
const TOKEN_KEY = 'lidarspace.token';
const ROOM_KEY = 'lidarspace.room';
/** Foreground points older than this (scan time) are no longer drawn, seconds. */
const POINTS_MAX_AGE_S = 1.0;
/** A live frame this far before the previous one means a new recording: trails restart, seconds. */
const STAMP_RESET_S = 5.0;
/** Most errors kept in the state. */
const MAX_ERRORS = 50;
/** While the heatmap of a live session is shown, it is refreshed this often, milliseconds. */
const LIVE_HEATMAP_REFRESH_MS = 15000;
/** Most recent zone events listed. */
const MAX_ZONE_EVENTS = 50;
/** Rows per page of a session's events table, and most rows it keeps ("More" stops there). */
const EVENTS_PAGE = 50;
const MAX_EVENT_ROWS = 5000;
/** The chart reads at most this many pages of 10000 enter/exit events, and the stats of this many zones. */
const CHART_EVENT_PAGES = 20;
const CHART_MAX_ZONES = 16;

const $ = (id) => document.getElementById(id);

const state = {
  /** The read token in use. */
  token: '',
  /** The room shown: its id, and the Room object once known. */
  roomId: '',
  room: null,
  rooms: [],
  /** Sensors of the room, each with sensor_id and pose. */
  sensors: [],
  /** The room's sessions, newest first. */
  sessions: [],
  /** 'live' or 'playback'. */
  mode: 'live',
  /** Live stream status: disconnected | connecting | live | reconnecting | error. */
  status: 'disconnected',
  statusDetail: '',
  /** The session the live stream is on (from hello/session messages). */
  liveSessionId: null,
  livePeople: [],
  /** Per track id: recent live positions [{t, x, y}], oldest first. */
  liveTrails: new Map(),
  liveSegments: [],
  liveStamp: null,
  framesReceived: 0,
  pointsReceived: 0,
  /** Per sensor id: the newest foreground points {stamp, xy}. */
  points: new Map(),
  playback: {
    sessionId: null,
    loading: false,
    playing: false,
    t: 0,
    t0: 0,
    t1: 0,
    speed: 1,
    tracks: [],
    segments: [],
    people: [],
  },
  heatmap: null,
  heatmapImage: null,
  heatmapSessionId: null,
  calibration: null,
  /** The room's zones and lines (current definitions), their newest counts by id, recent events. */
  zones: [],
  zoneCounts: new Map(),
  zoneEvents: [],
  /** The zone an admin is drawing ({kind, points, errors}), or editing (also its `id`, `version`), or null. */
  draft: null,
  /** The problem pointers of the last refused zone change, shown next to their fields. */
  zoneErrors: [],
  /** The played-back session's occupancy chart: {sessionId, loading, complete, t0, t1, zones, points}. */
  chart: null,
  /** The played-back session's events table: {sessionId, type, zone, events, nextCursor, loading}. */
  sessionEvents: null,
  /** The admin token for zone changes: kept in memory only, never stored. */
  adminToken: '',
  errors: [],
  options: {
    trails: true,
    trailSeconds: 5,
    velocity: true,
    map: true,
    points: false,
    heatmap: false,
    calibration: false,
  },
};

const api = new Api(() => state.token);
const camera = new Camera();
const canvas = $('view');
const ctx = canvas.getContext('2d');
let dirty = true;
/** Whether the camera was fitted to the current room (fit once, then the user's view is kept). */
let fitted = false;
let lastFrameTime = null;
let heatmapTimer = null;
/** The draft vertex being dragged ({index, id: pointer id}), or null. */
let vertexDrag = null;
/** Bumped on each room change so answers for an older room are dropped. */
let roomGeneration = 0;

const live = new LiveConnection(api, {
  onStatus(status, detail) {
    state.status = status;
    state.statusDetail = detail;
    updateStatus();
  },
  onMessage: handleLiveMessage,
  onError: reportError,
});

function reportError(message) {
  state.errors.push({ at: new Date().toISOString(), message: String(message) });
  if (state.errors.length > MAX_ERRORS) state.errors.splice(0, state.errors.length - MAX_ERRORS);
  const list = $('errors');
  list.replaceChildren(
    ...state.errors.slice(-5).map((e) => {
      const li = document.createElement('li');
      li.textContent = e.message;
      return li;
    }),
  );
}

function clearErrors() {
  state.errors.length = 0;
  $('errors').replaceChildren();
}

// ---------------------------------------------------------------- live stream

function handleLiveMessage(msg) {
  switch (msg.type) {
    case 'hello':
      onHello(msg);
      break;
    case 'frame':
      onFrame(msg);
      break;
    case 'map':
      if (Array.isArray(msg.segments)) {
        state.liveSegments = msg.segments;
        dirty = true;
      }
      break;
    case 'points':
      if (typeof msg.sensor_id === 'string' && Array.isArray(msg.xy)) {
        state.points.set(msg.sensor_id, { stamp: Number.isFinite(msg.stamp) ? msg.stamp : null, xy: msg.xy });
        state.pointsReceived += 1;
        dirty = true;
      }
      break;
    case 'session':
      onSessionMessage(msg);
      break;
    case 'counts':
      onCounts(msg);
      break;
    case 'event':
      onZoneEvent(msg.event);
      break;
    case 'sensor':
      // A sensor declared down (silent: frames no longer wait for it) or back up.
      for (const sensor of state.sensors) {
        if (sensor.sensor_id === msg.sensor_id) sensor.down = msg.state === 'down';
      }
      dirty = true;
      break;
    case 'sensor_bump':
      // The sensor's view no longer matches the others' (bumped), or matches again.
      for (const sensor of state.sensors) {
        if (sensor.sensor_id !== msg.sensor_id) continue;
        sensor.bump = msg.bumped
          ? { dx: Number(msg.offset_x_m), dy: Number(msg.offset_y_m), dtheta: Number(msg.offset_theta_rad) }
          : null;
      }
      dirty = true;
      break;
    default:
      // Newer servers may send more types; they are not errors.
      break;
  }
}

function onHello(msg) {
  const sessionChanged = msg.session_id !== state.liveSessionId;
  state.liveSessionId = typeof msg.session_id === 'string' ? msg.session_id : null;
  if (msg.room && typeof msg.room === 'object') setRoom({ ...state.room, ...msg.room });
  if (msg.sensors !== undefined) {
    const sensors = normalizeSensors(msg.sensors);
    if (sensors.length > 0) state.sensors = sensors;
  }
  if (sessionChanged) resetLive();
  if (state.liveSessionId) loadLiveMap(state.liveSessionId);
  refreshSessions();
  updateSessionInfo();
  dirty = true;
}

function onSessionMessage(msg) {
  if (msg.state === 'open' && typeof msg.session_id === 'string' && msg.session_id !== state.liveSessionId) {
    state.liveSessionId = msg.session_id;
    resetLive();
    loadLiveMap(msg.session_id);
  } else if (msg.state === 'closed' && msg.session_id === state.liveSessionId) {
    // Nobody is live until the next session opens; its map stays on screen meanwhile.
    state.livePeople = [];
    state.liveTrails.clear();
    state.points.clear();
    dirty = true;
  }
  refreshSessions();
  updateSessionInfo();
}

function resetLive() {
  state.livePeople = [];
  state.liveTrails.clear();
  state.liveSegments = [];
  state.points.clear();
  state.liveStamp = null;
  dirty = true;
}

function onFrame(msg) {
  if (!Number.isFinite(msg.stamp) || !Array.isArray(msg.people)) return;
  const stamp = msg.stamp;
  if (state.liveStamp !== null && stamp < state.liveStamp - STAMP_RESET_S) state.liveTrails.clear();
  state.liveStamp = stamp;
  state.framesReceived += 1;
  const horizon = stamp - state.options.trailSeconds;
  const people = [];
  for (const p of msg.people) {
    if (!p || !Number.isFinite(p.x) || !Number.isFinite(p.y)) continue;
    const key = String(p.track_id);
    let trail = state.liveTrails.get(key);
    if (!trail) {
      trail = [];
      state.liveTrails.set(key, trail);
    }
    if (trail.length === 0 || trail[trail.length - 1].t < stamp) trail.push({ t: stamp, x: p.x, y: p.y });
    people.push({
      track_id: p.track_id,
      x: p.x,
      y: p.y,
      vx: Number.isFinite(p.vx) ? p.vx : 0,
      vy: Number.isFinite(p.vy) ? p.vy : 0,
      trail,
    });
  }
  for (const [key, trail] of state.liveTrails) {
    let drop = 0;
    while (drop < trail.length && trail[drop].t < horizon) drop++;
    if (drop > 0) trail.splice(0, drop);
    if (trail.length === 0) state.liveTrails.delete(key);
  }
  state.livePeople = people;
  dirty = true;
}

async function loadLiveMap(sessionId) {
  const generation = roomGeneration;
  try {
    const map = await api.map(sessionId);
    if (generation !== roomGeneration || sessionId !== state.liveSessionId) return;
    // A map message may have come in meanwhile; it is newer than this answer.
    if (state.liveSegments.length === 0 && map && Array.isArray(map.segments)) {
      state.liveSegments = map.segments;
      dirty = true;
    }
  } catch (err) {
    if (generation === roomGeneration) reportError(`map: ${err.message}`);
  }
}

// ---------------------------------------------------------------- zones

function onCounts(msg) {
  if (!Array.isArray(msg.zones)) return;
  for (const c of msg.zones) if (c && Number.isFinite(c.zone_id)) state.zoneCounts.set(c.zone_id, c);
  // Counts for a zone the viewer does not know yet: someone defined it meanwhile.
  if (msg.zones.some((c) => c && !state.zones.some((z) => Number(z.id) === c.zone_id))) loadZones(roomGeneration);
  renderZoneList();
  dirty = true;
}

function onZoneEvent(event) {
  if (!event || typeof event.type !== 'string') return;
  state.zoneEvents.push(event);
  if (state.zoneEvents.length > MAX_ZONE_EVENTS) state.zoneEvents.splice(0, state.zoneEvents.length - MAX_ZONE_EVENTS);
  renderZoneEvents();
}

let zonesInFlight = false;
async function loadZones(generation) {
  if (zonesInFlight || !state.roomId) return;
  zonesInFlight = true;
  try {
    const zones = await api.zones(state.roomId);
    if (generation !== roomGeneration) return;
    state.zones = zones;
    renderZoneList();
    // The events list names zones by their current definitions.
    renderZoneEvents();
    dirty = true;
  } catch (err) {
    if (generation === roomGeneration) reportError(`zones: ${err.message}`);
  } finally {
    zonesInFlight = false;
  }
}

function renderZoneList() {
  const editing = state.draft && state.draft.id !== undefined ? state.draft.id : '';
  const key = state.zones.map((z) => `${z.id}.${z.version}:${zoneLabel(z, state.zoneCounts.get(Number(z.id)))}`).join('|') + `|${Boolean(state.adminToken)}|${editing}`;
  const list = $('zones-list');
  if (list.dataset.key === key) return;
  list.dataset.key = key;
  list.replaceChildren(
    ...state.zones.map((z) => {
      const li = document.createElement('li');
      const count = state.zoneCounts.get(Number(z.id));
      li.dataset.zoneId = String(z.id);
      li.dataset.version = String(z.version ?? '');
      li.dataset.occupancy = String(count ? count.occupancy : 0);
      if (String(editing) === String(z.id)) li.classList.add('editing');
      const label = document.createElement('span');
      label.textContent = zoneLabel(z, count);
      li.append(label);
      if (z.kind !== 'line' && count) {
        const moves = document.createElement('span');
        moves.className = 'muted';
        moves.textContent = `${count.entries} entries · ${count.exits} exits`;
        li.append(moves);
      }
      if (state.adminToken) {
        const edit = document.createElement('button');
        edit.type = 'button';
        edit.textContent = 'Edit';
        edit.className = 'zone-edit';
        edit.addEventListener('click', () => startEdit(z.id));
        li.append(edit);
        const remove = document.createElement('button');
        remove.type = 'button';
        remove.textContent = 'Delete';
        remove.className = 'zone-delete';
        remove.addEventListener('click', () => deleteZone(z.id));
        li.append(remove);
      }
      return li;
    }),
  );
}

function renderZoneEvents() {
  const rows = state.zoneEvents.slice(-8).reverse().map((e) => {
    const tr = document.createElement('tr');
    const zone = state.zones.find((z) => Number(z.id) === e.zone_id);
    const what = e.type === 'crossing' ? `crossing ${e.direction || ''}` : e.type;
    for (const text of [Number.isFinite(e.stamp) ? e.stamp.toFixed(1) : '', zone ? zone.name : `#${e.zone_id}`, what, e.track_id === undefined || e.track_id === null ? '' : `#${e.track_id}`]) {
      const td = document.createElement('td');
      td.textContent = text;
      tr.append(td);
    }
    return tr;
  });
  $('zone-events').replaceChildren(...rows);
}

function startDraft(kind) {
  if (!state.adminToken) {
    reportError('zones: paste an admin token to draw zones');
    return;
  }
  if (state.draft && state.draft.id !== undefined) clearZoneForm();
  state.draft = newDraft(kind);
  showZoneErrors([]);
  updateDraftControls();
  renderZoneList();
  dirty = true;
}

/** Edits zone `zoneId`: its vertices become draggable handles and its fields fill the form. */
function startEdit(zoneId) {
  const zone = state.zones.find((z) => String(z.id) === String(zoneId));
  if (!zone || !state.adminToken || !Array.isArray(zone.points)) return;
  state.draft = editDraft(zone);
  $('zone-name').value = zone.name || '';
  $('zone-capacity').value = Number.isFinite(zone.capacity) ? String(zone.capacity) : '';
  $('zone-loitering').value = Number.isFinite(zone.loitering_s) ? String(zone.loitering_s) : '';
  showZoneErrors([]);
  updateDraftControls();
  renderZoneList();
  dirty = true;
}

function clearZoneForm() {
  $('zone-name').value = '';
  $('zone-capacity').value = '';
  $('zone-loitering').value = '';
}

function cancelDraft() {
  if (state.draft && state.draft.id !== undefined) clearZoneForm();
  state.draft = null;
  vertexDrag = null;
  showZoneErrors([]);
  updateDraftControls();
  renderZoneList();
  dirty = true;
}

/** A number field's value, or NaN when it is empty (no capacity, no threshold). */
function numberField(id) {
  const raw = $(id).value.trim();
  return raw === '' ? NaN : Number(raw);
}

/** Saves the draft: a new zone (POST) or the edited zone's next version (PUT). */
async function finishDraft() {
  const draft = state.draft;
  if (!draft) return;
  const name = $('zone-name').value.trim() || (draft.id !== undefined ? '' : draft.kind === 'line' ? 'line' : 'zone');
  const body = draftBody(draft, name, numberField('zone-capacity'), numberField('zone-loitering'));
  const generation = roomGeneration;
  try {
    if (draft.id !== undefined) await api.updateZone(state.roomId, draft.id, body, state.adminToken);
    else await api.createZone(state.roomId, body, state.adminToken);
    if (generation !== roomGeneration || state.draft !== draft) return;
    if (draft.id !== undefined) clearZoneForm();
    state.draft = null;
    vertexDrag = null;
    showZoneErrors([]);
    updateDraftControls();
    await loadZones(generation);
  } catch (err) {
    // Keep the draft, so the shape or the fields can be fixed where the pointers say.
    if (generation !== roomGeneration) return;
    if (err.errors && err.errors.length > 0) {
      draft.errors = err.errors;
      showZoneErrors(err.errors);
    } else reportError(`zone: ${err.message}`);
  }
  dirty = true;
}

/** Puts each problem pointer and its detail next to the field it is about. */
function showZoneErrors(errors) {
  state.zoneErrors = errors.slice();
  const byField = new Map();
  for (const e of errors) {
    const field = fieldOfPointer(e.pointer);
    if (!byField.has(field)) byField.set(field, []);
    byField.get(field).push(`${e.pointer || '(body)'}: ${e.detail}`);
  }
  for (const el of document.querySelectorAll('#zones .field-error')) {
    el.textContent = (byField.get(el.dataset.field) || []).join(' · ');
  }
  for (const [field, input] of [['name', 'zone-name'], ['capacity', 'zone-capacity'], ['loitering_s', 'zone-loitering']]) {
    $(input).setAttribute('aria-invalid', String(byField.has(field)));
  }
}

async function deleteZone(zoneId) {
  const generation = roomGeneration;
  try {
    await api.deleteZone(state.roomId, zoneId, state.adminToken);
    state.zoneCounts.delete(Number(zoneId));
    await loadZones(generation);
  } catch (err) {
    if (generation === roomGeneration) reportError(`zone: ${err.message}`);
  }
}

function updateDraftControls() {
  const draft = state.draft;
  document.body.dataset.drafting = draft ? draft.kind : '';
  const editing = Boolean(draft) && draft.id !== undefined;
  $('finish-zone').disabled = !draft || (!editing && (draft.kind !== 'polygon' || draft.points.length < 3));
  $('finish-zone').textContent = editing ? 'Save' : 'Finish';
  $('cancel-zone').disabled = !draft;
  $('draw-zone').disabled = !state.adminToken;
  $('draw-line').disabled = !state.adminToken;
  $('zone-hint').textContent = !draft
    ? state.adminToken ? '' : 'an admin token lets you draw and edit zones'
    : editing
      ? `editing ${draft.kind === 'line' ? 'line' : 'zone'} #${draft.id} (version ${draft.version}): drag its ${draft.kind === 'line' ? 'ends' : 'corners'}, change its fields, then Save`
      : draft.kind === 'line'
      ? `click the line's two ends ("in" is its left side) · ${draft.points.length}/2`
      : `click the corners, then Finish · ${draft.points.length} points`;
}

// ---------------------------------------------------------------- rooms and sessions

function setRoom(room) {
  state.room = room;
  const w = room && Number.isFinite(room.width_m) ? room.width_m : null;
  const d = room && Number.isFinite(room.depth_m) ? room.depth_m : null;
  $('room-info').textContent = w !== null && d !== null ? `${w} m × ${d} m` : '';
  if (!fitted && w !== null && d !== null && w > 0 && d > 0) fitView();
  dirty = true;
}

function fitView() {
  const w = state.room && Number.isFinite(state.room.width_m) ? state.room.width_m : 0;
  const d = state.room && Number.isFinite(state.room.depth_m) ? state.room.depth_m : 0;
  let x0 = 0;
  let y0 = 0;
  let x1 = w;
  let y1 = d;
  for (const s of state.sensors) {
    if (s.pose && Number.isFinite(s.pose.x) && Number.isFinite(s.pose.y)) {
      x0 = Math.min(x0, s.pose.x);
      y0 = Math.min(y0, s.pose.y);
      x1 = Math.max(x1, s.pose.x);
      y1 = Math.max(y1, s.pose.y);
    }
  }
  if (w > 0 && d > 0) camera.fit(x0, y0, x1, y1, 40);
  // No room yet: a plain 10 m view around the origin until one arrives.
  else camera.fit(Math.min(x0, -1), Math.min(y0, -1), Math.max(x1, 9), Math.max(y1, 7), 40);
  fitted = w > 0 && d > 0;
  dirty = true;
}

async function start() {
  roomGeneration += 1;
  const generation = roomGeneration;
  live.stop();
  clearErrors();
  stopPlayback();
  state.mode = 'live';
  document.body.dataset.mode = 'live';
  state.liveSessionId = null;
  state.sessions = [];
  state.sensors = [];
  state.calibration = null;
  state.zones = [];
  state.zoneCounts = new Map();
  state.zoneEvents = [];
  state.draft = null;
  vertexDrag = null;
  state.chart = null;
  state.sessionEvents = null;
  showZoneErrors([]);
  renderZoneList();
  renderZoneEvents();
  renderSessionZones();
  renderSessionEvents();
  updateDraftControls();
  state.heatmap = null;
  state.heatmapImage = null;
  state.heatmapSessionId = null;
  resetLive();
  fitted = false;
  renderSessionOptions();
  updatePlaybackControls();
  if (!state.token) {
    state.status = 'error';
    state.statusDetail = 'no read token';
    updateStatus();
    reportError('no read token: paste one, or open the URL the demo prints');
    return;
  }

  let rooms = [];
  try {
    rooms = await api.rooms();
  } catch (err) {
    // A read token may not list rooms; the room from the URL still works.
    if (!state.roomId) {
      reportError(`rooms: ${err.message}`);
      return;
    }
  }
  if (generation !== roomGeneration) return;
  state.rooms = rooms;
  if (!state.roomId && rooms.length > 0) state.roomId = String(rooms[0].id);
  renderRoomOptions();
  if (!state.roomId) {
    reportError('no room: this token sees no rooms');
    return;
  }
  sessionStorage.setItem(ROOM_KEY, state.roomId);
  const known = rooms.find((r) => String(r.id) === state.roomId);
  if (known) setRoom(known);
  else {
    try {
      const room = await api.room(state.roomId);
      if (generation !== roomGeneration) return;
      setRoom(room);
    } catch (err) {
      reportError(`room: ${err.message}`);
    }
  }

  live.start(state.roomId, { points: state.options.points });
  // Calibrations are read when the calibration layer is on, not on every start.
  const calibration = state.options.calibration ? loadCalibration(generation) : Promise.resolve();
  await Promise.all([loadSensors(generation), refreshSessions(), calibration, loadZones(generation)]);
}

async function loadSensors(generation) {
  try {
    const sensors = await api.sensors(state.roomId);
    if (generation !== roomGeneration) return;
    state.sensors = sensors;
    if (fitted) fitView();
    dirty = true;
  } catch (err) {
    if (generation === roomGeneration) reportError(`sensors: ${err.message}`);
  }
}

async function loadCalibration(generation) {
  try {
    const calibrations = await api.calibrations(state.roomId);
    if (generation !== roomGeneration) return;
    state.calibration = calibrations.length > 0 ? calibrations[0] : null;
  } catch (err) {
    if (generation === roomGeneration) reportError(`calibrations: ${err.message}`);
  }
  updateCalibrationInfo();
  dirty = true;
}

let sessionsInFlight = null;
let sessionsAgain = false;

/** Reloads the room's sessions; calls during a load coalesce into one more load. */
async function refreshSessions() {
  if (!state.roomId) return;
  if (sessionsInFlight) {
    sessionsAgain = true;
    return sessionsInFlight;
  }
  const generation = roomGeneration;
  sessionsInFlight = (async () => {
    do {
      sessionsAgain = false;
      try {
        const sessions = await api.sessions(state.roomId);
        if (generation !== roomGeneration) return;
        state.sessions = sessions;
        renderSessionOptions();
      } catch (err) {
        if (generation === roomGeneration) reportError(`sessions: ${err.message}`);
      }
    } while (sessionsAgain && generation === roomGeneration);
  })();
  try {
    await sessionsInFlight;
  } finally {
    sessionsInFlight = null;
  }
}

function renderRoomOptions() {
  const select = $('room-select');
  const rooms = state.rooms.slice();
  if (state.roomId && !rooms.some((r) => String(r.id) === state.roomId)) rooms.unshift({ id: state.roomId });
  select.replaceChildren(
    ...rooms.map((r) => {
      const o = document.createElement('option');
      o.value = String(r.id);
      o.textContent = r.name ? `${r.name} (${r.id})` : String(r.id);
      return o;
    }),
  );
  select.value = state.roomId;
}

function sessionLabel(s) {
  const opened = formatTime(s.opened_at);
  return `${opened} · ${s.state || '?'} · ${s.id}`;
}

function renderSessionOptions() {
  const select = $('session-select');
  const selected = state.mode === 'playback' ? state.playback.sessionId : '';
  const liveOption = document.createElement('option');
  liveOption.value = '';
  liveOption.textContent = "Live (room's open session)";
  const options = [liveOption];
  for (const s of state.sessions) {
    if (!s || s.id === undefined) continue;
    const o = document.createElement('option');
    o.value = String(s.id);
    o.dataset.state = String(s.state || '');
    o.textContent = sessionLabel(s);
    options.push(o);
  }
  select.replaceChildren(...options);
  select.value = selected && options.some((o) => o.value === selected) ? selected : '';
  select.dataset.count = String(options.length - 1);
}

function updateSessionInfo() {
  const info = $('session-info');
  if (state.mode === 'playback') {
    const s = state.sessions.find((x) => String(x.id) === state.playback.sessionId);
    info.textContent = s ? `playback of ${s.id} (${s.state})` : `playback of ${state.playback.sessionId}`;
  } else {
    info.textContent = state.liveSessionId ? `live: session ${state.liveSessionId}` : 'live: waiting for a session';
  }
}

function formatTime(value) {
  let date = null;
  if (typeof value === 'number' && Number.isFinite(value)) date = new Date(value * 1000);
  else if (typeof value === 'string') {
    const ms = Date.parse(value);
    if (Number.isFinite(ms)) date = new Date(ms);
  }
  if (!date) return value === undefined ? '' : String(value);
  return date.toISOString().replace('T', ' ').replace(/\.\d+Z$/, 'Z');
}

// ---------------------------------------------------------------- playback

async function selectSession(sessionId) {
  state.chart = null;
  state.sessionEvents = null;
  renderSessionZones();
  if (!sessionId) {
    stopPlayback();
    state.mode = 'live';
    document.body.dataset.mode = 'live';
    renderSessionZones();
    updatePlaybackControls();
    updateSessionInfo();
    if (state.options.heatmap) loadHeatmap();
    dirty = true;
    return;
  }
  const session = state.sessions.find((s) => String(s.id) === sessionId);
  if (session && session.state === 'open') {
    // The open session is what the room's live stream shows.
    $('session-select').value = '';
    return selectSession('');
  }
  stopPlayback();
  state.mode = 'playback';
  document.body.dataset.mode = 'playback';
  const pb = state.playback;
  pb.sessionId = sessionId;
  pb.loading = true;
  pb.tracks = [];
  pb.segments = [];
  pb.people = [];
  pb.t = pb.t0 = pb.t1 = 0;
  updatePlaybackControls();
  updateSessionInfo();
  $('playback-time').textContent = 'loading tracks…';
  dirty = true;
  const generation = roomGeneration;
  const stillWanted = () => generation === roomGeneration && state.mode === 'playback' && pb.sessionId === sessionId;
  const tracksLoad = api
    .tracks(sessionId, (n) => {
      if (stillWanted()) $('playback-time').textContent = `loading tracks… ${n}`;
    })
    .then((raw) => {
      if (!stillWanted()) return;
      const prepared = prepareTracks(raw);
      pb.tracks = prepared.tracks;
      pb.t0 = prepared.t0;
      pb.t1 = prepared.t1;
      pb.t = prepared.t0;
      pb.people = peopleAt(pb.tracks, pb.t, state.options.trailSeconds);
      if (state.options.heatmap) setHeatmap(sessionId, pb.tracks);
    })
    .catch((err) => {
      if (stillWanted()) reportError(`tracks: ${err.message}`);
    });
  const mapLoad = api
    .map(sessionId)
    .then((map) => {
      if (stillWanted() && map && Array.isArray(map.segments)) pb.segments = map.segments;
    })
    .catch((err) => {
      if (stillWanted()) reportError(`map: ${err.message}`);
    });
  await Promise.all([tracksLoad, mapLoad]);
  if (!stillWanted()) return;
  pb.loading = false;
  updatePlaybackControls();
  dirty = true;
  await Promise.all([loadChart(sessionId, stillWanted), loadSessionEvents(sessionId)]);
}

function stopPlayback() {
  state.playback.playing = false;
  lastFrameTime = null;
}

function togglePlay() {
  const pb = state.playback;
  if (state.mode !== 'playback' || pb.loading || pb.tracks.length === 0) return;
  if (pb.playing) {
    pb.playing = false;
  } else {
    if (pb.t >= pb.t1) pb.t = pb.t0;
    pb.playing = true;
    lastFrameTime = null;
  }
  updatePlaybackControls();
}

function seek(t) {
  const pb = state.playback;
  pb.t = Math.min(pb.t1, Math.max(pb.t0, t));
  pb.people = peopleAt(pb.tracks, pb.t, state.options.trailSeconds);
  updatePlaybackTime();
  dirty = true;
}

function updatePlaybackControls() {
  const pb = state.playback;
  const ready = state.mode === 'playback' && !pb.loading && pb.tracks.length > 0;
  $('playback').classList.toggle('disabled', !ready);
  $('play').disabled = !ready;
  $('play').textContent = pb.playing ? 'Pause' : 'Play';
  $('play').dataset.playing = String(pb.playing);
  const scrubber = $('scrubber');
  scrubber.disabled = !ready;
  scrubber.max = String(Math.max(0, pb.t1 - pb.t0));
  updatePlaybackTime();
}

function updatePlaybackTime() {
  const pb = state.playback;
  const label = $('playback-time');
  if (state.mode !== 'playback') {
    label.textContent = 'pick a closed session to play it back';
    return;
  }
  if (pb.loading) return;
  if (pb.tracks.length === 0) {
    label.textContent = 'this session has no tracks';
    return;
  }
  const rel = pb.t - pb.t0;
  $('scrubber').value = String(rel);
  label.textContent = `${rel.toFixed(1)} s / ${(pb.t1 - pb.t0).toFixed(1)} s · ${formatTime(pb.t)}`;
}

// ---------------------------------------------------------------- a session's zones: chart and events

/** The name of zone `id` for the chart and the table: the current definition's, else its id. */
function zoneName(id) {
  const zone = state.zones.find((z) => Number(z.id) === Number(id));
  return zone ? zone.name : `#${id}`;
}

/**
 * Loads the played-back session's occupancy chart: every enter/exit event of
 * the session (for the step lines) and each polygon zone's per-minute stats
 * over the session's time range.
 */
async function loadChart(sessionId, stillWanted) {
  const pb = state.playback;
  const chart = { sessionId, loading: true, complete: true, t0: pb.t0, t1: pb.t1, zones: [], points: 0 };
  state.chart = chart;
  renderSessionZones();
  const wanted = () => stillWanted() && state.chart === chart;
  try {
    const { events, complete } = await api.allEvents(sessionId, { types: 'enter,exit', limit: 10000 }, CHART_EVENT_PAGES);
    if (!wanted()) return;
    // The events may reach past the stored tracks (a track's last point is kept less often).
    for (const e of events) {
      if (!Number.isFinite(e.stamp)) continue;
      if (chart.t1 <= chart.t0) chart.t0 = chart.t1 = e.stamp;
      chart.t0 = Math.min(chart.t0, e.stamp);
      chart.t1 = Math.max(chart.t1, e.stamp);
    }
    const series = occupancySeries(events, chart.t0, chart.t1);
    const ids = new Set(series.keys());
    for (const z of state.zones) if (z.kind !== 'line') ids.add(Number(z.id));
    const zoneIds = [...ids].sort((a, b) => a - b).slice(0, CHART_MAX_ZONES);
    const stats = await Promise.all(
      zoneIds.map((id) =>
        api.zoneStats(state.roomId, id, '1m', chart.t0, chart.t1).catch((err) => {
          // A zone deleted and pruned since has no stats: its line from the events still stands.
          if (err.status !== 404) reportError(`zone stats: ${err.message}`);
          return null;
        }),
      ),
    );
    if (!wanted()) return;
    chart.complete = complete;
    chart.zones = zoneIds.map((id, i) => ({
      zone_id: id,
      name: zoneName(id),
      steps: series.get(id) || [],
      buckets: stats[i] && Array.isArray(stats[i].buckets) ? stats[i].buckets : [],
      bucket_s: stats[i] && Number.isFinite(stats[i].bucket_s) ? stats[i].bucket_s : 60,
    }));
  } catch (err) {
    if (wanted()) reportError(`session events: ${err.message}`);
  }
  if (!wanted()) return;
  chart.loading = false;
  renderSessionZones();
  dirty = true;
}

/** (Re)loads the first page of the session's events table with the chosen filters. */
async function loadSessionEvents(sessionId) {
  const table = {
    sessionId,
    type: $('events-type').value,
    zone: $('events-zone').value,
    events: [],
    nextCursor: null,
    loading: false,
  };
  state.sessionEvents = table;
  await moreSessionEvents();
}

/** Appends the next page of the events table. */
async function moreSessionEvents() {
  const table = state.sessionEvents;
  if (!table || table.loading) return;
  if (table.events.length > 0 && table.nextCursor === null) return;
  table.loading = true;
  renderSessionEvents();
  try {
    const page = await api.eventsPage(table.sessionId, {
      types: table.type,
      zone: table.zone,
      limit: EVENTS_PAGE,
      cursor: table.nextCursor,
    });
    if (state.sessionEvents !== table) return;
    const events = Array.isArray(page && page.events) ? page.events : [];
    table.events.push(...events.slice(0, MAX_EVENT_ROWS - table.events.length));
    table.nextCursor = page && typeof page.next_cursor === 'string' && table.events.length < MAX_EVENT_ROWS ? page.next_cursor : null;
  } catch (err) {
    if (state.sessionEvents === table) reportError(`session events: ${err.message}`);
  }
  table.loading = false;
  renderSessionEvents();
}

function renderSessionZones() {
  const section = $('session-zones');
  section.hidden = state.mode !== 'playback';
  const chart = state.chart;
  const legend = $('chart-legend');
  if (!chart) {
    legend.textContent = '';
    drawChart();
    return;
  }
  if (chart.loading) legend.textContent = 'loading zone events…';
  else if (chart.zones.length === 0) legend.textContent = 'no zones in this session';
  else {
    legend.replaceChildren(
      ...chart.zones.map((z, i) => {
        const item = document.createElement('span');
        item.style.color = ZONE_COLOURS[i % ZONE_COLOURS.length];
        item.textContent = `■ ${z.name} `;
        return item;
      }),
      document.createTextNode(`— people inside (events); dashes: per-minute mean (stats)${chart.complete ? '' : ' · first events only'}`),
    );
  }
  // The zone filter lists the chart's zones and the room's current ones.
  const select = $('events-zone');
  const ids = new Set(chart.zones.map((z) => z.zone_id));
  for (const z of state.zones) ids.add(Number(z.id));
  const chosen = select.value;
  const all = document.createElement('option');
  all.value = '';
  all.textContent = 'all zones';
  select.replaceChildren(
    all,
    ...[...ids].sort((a, b) => a - b).map((id) => {
      const o = document.createElement('option');
      o.value = String(id);
      o.textContent = zoneName(id);
      return o;
    }),
  );
  select.value = [...select.options].some((o) => o.value === chosen) ? chosen : '';
  drawChart();
}

/** Redraws the chart (with the playback cursor); the canvas carries the number of points drawn. */
function drawChart() {
  const el = $('occupancy-chart');
  const chartCtx = el.getContext('2d');
  const chart = state.chart;
  const dpr = window.devicePixelRatio || 1;
  const w = el.clientWidth || 256;
  const h = el.clientHeight || 140;
  if (el.width !== Math.round(w * dpr)) el.width = Math.round(w * dpr);
  if (el.height !== Math.round(h * dpr)) el.height = Math.round(h * dpr);
  chartCtx.setTransform(dpr, 0, 0, dpr, 0, 0);
  if (!chart || chart.loading) {
    chartCtx.clearRect(0, 0, w, h);
    el.dataset.points = '0';
    return;
  }
  const cursor = state.mode === 'playback' ? state.playback.t : null;
  chart.points = drawOccupancyChart(chartCtx, w, h, chart.zones, chart.t0, chart.t1, cursor);
  el.dataset.points = String(chart.points);
}

function renderSessionEvents() {
  const table = state.sessionEvents;
  const rows = table
    ? table.events.map((e) => {
        const tr = document.createElement('tr');
        tr.dataset.eventId = e.id;
        const rel = Number.isFinite(e.stamp) ? (e.stamp - state.playback.t0).toFixed(1) : '';
        for (const text of [rel, zoneName(e.zone_id), eventText(e), e.track_id === undefined || e.track_id === null ? '' : `#${e.track_id}`]) {
          const td = document.createElement('td');
          td.textContent = text;
          tr.append(td);
        }
        return tr;
      })
    : [];
  $('session-events').replaceChildren(...rows);
  $('events-more').disabled = !table || table.loading || table.nextCursor === null;
  $('events-info').textContent = !table
    ? ''
    : table.loading
      ? 'loading…'
      : `${table.events.length} event${table.events.length === 1 ? '' : 's'}${table.nextCursor === null ? '' : ', more to load'}`;
}

/** An event as the tables show it: its type and what it carries. */
function eventText(e) {
  switch (e.type) {
    case 'crossing':
      return `crossing ${e.direction || ''}`;
    case 'enter':
      return `enter (${e.cause || '?'})`;
    case 'exit':
      return `exit (${e.cause || '?'}) ${Number.isFinite(e.dwell_s) ? `${e.dwell_s.toFixed(1)} s` : ''}`;
    case 'loitering':
      return `loitering ${Number.isFinite(e.dwell_s) ? `${e.dwell_s.toFixed(0)} s` : ''}`;
    case 'over_capacity':
      return `over capacity ${e.occupancy}/${e.capacity}`;
    default:
      return String(e.type);
  }
}

// ---------------------------------------------------------------- heatmap and calibration

function setHeatmap(sessionId, tracks) {
  state.heatmap = occupancy(tracks, state.room, 0.1);
  state.heatmapImage = heatmapImage(state.heatmap);
  state.heatmapSessionId = sessionId;
  dirty = true;
}

/** Loads the heatmap of the session on screen: the playback session's tracks, or the live session's so far. */
async function loadHeatmap() {
  if (heatmapTimer !== null) {
    clearTimeout(heatmapTimer);
    heatmapTimer = null;
  }
  if (!state.options.heatmap) return;
  if (state.mode === 'playback') {
    if (!state.playback.loading) setHeatmap(state.playback.sessionId, state.playback.tracks);
    return;
  }
  const sessionId = state.liveSessionId;
  if (sessionId) {
    const generation = roomGeneration;
    try {
      const raw = await api.tracks(sessionId);
      if (generation === roomGeneration && state.mode === 'live' && state.options.heatmap && sessionId === state.liveSessionId) {
        setHeatmap(sessionId, prepareTracks(raw).tracks);
      }
    } catch (err) {
      if (generation === roomGeneration) reportError(`heatmap tracks: ${err.message}`);
    }
  }
  if (state.options.heatmap && state.mode === 'live') heatmapTimer = setTimeout(loadHeatmap, LIVE_HEATMAP_REFRESH_MS);
}

function updateCalibrationInfo() {
  const info = $('calibration-info');
  const c = state.calibration;
  if (!state.options.calibration) {
    info.textContent = '';
    return;
  }
  if (!c) {
    info.textContent = 'no calibration yet';
    return;
  }
  const rms = Number.isFinite(c.rms_m) ? `rms ${(c.rms_m * 1000).toFixed(1)} mm` : '';
  const placements = Array.isArray(c.placements) ? ` · ${c.placements.length} rod placements` : '';
  info.textContent = `newest: ${formatTime(c.created_at)} ${rms}${placements}${c.applied ? ' · applied' : ''}`;
}

// ---------------------------------------------------------------- drawing and the page

function displayedPeople() {
  return state.mode === 'playback' ? state.playback.people : state.livePeople;
}

function displayedSegments() {
  return state.mode === 'playback' ? state.playback.segments : state.liveSegments;
}

function visiblePoints() {
  if (state.mode !== 'live' || !state.options.points) return new Map();
  const newest = state.liveStamp;
  const out = new Map();
  for (const [id, pts] of state.points) {
    if (newest === null || pts.stamp === null || pts.stamp >= newest - POINTS_MAX_AGE_S) out.set(id, pts);
  }
  return out;
}

function resizeCanvas() {
  const rect = canvas.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(rect.width * dpr));
  const h = Math.max(1, Math.round(rect.height * dpr));
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w;
    canvas.height = h;
  }
  camera.width = Math.max(1, rect.width);
  camera.height = Math.max(1, rect.height);
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  if (!fitted) fitView();
  dirty = true;
}

function draw() {
  const people = displayedPeople();
  const segments = state.options.map ? displayedSegments() : [];
  const heatmapShown = state.options.heatmap && state.heatmapImage &&
    state.heatmapSessionId === (state.mode === 'playback' ? state.playback.sessionId : state.liveSessionId);
  drawScene(ctx, camera, {
    room: state.room,
    sensors: state.sensors,
    segments,
    people,
    points: visiblePoints(),
    heatmap: heatmapShown ? state.heatmapImage : null,
    calibration: state.calibration,
    zones: state.zones,
    zoneCounts: state.zoneCounts,
    zoneDraft: state.draft,
    options: { ...state.options, heatmap: Boolean(heatmapShown) },
  });
  canvas.dataset.people = String(people.length);
  canvas.dataset.frames = String(state.framesReceived);
  canvas.dataset.segments = String(segments.length);
  canvas.dataset.playbackT = state.mode === 'playback' ? String(state.playback.t) : '';
  if (state.mode === 'playback' && state.chart && !state.chart.loading) drawChart();
  updateStats(people, segments);
}

let statsKey = '';
function updateStats(people, segments) {
  const stamp = state.mode === 'playback' ? state.playback.t : state.liveStamp;
  $('stat-people').textContent = String(people.length);
  $('stat-frames').textContent = String(state.framesReceived);
  $('stat-segments').textContent = String(segments.length);
  $('stat-stamp').textContent = Number.isFinite(stamp) ? stamp.toFixed(2) : '–';
  // Rebuild the list only when it changes, not on every animation frame.
  const key = people.map((p) => `${p.track_id}:${p.x.toFixed(1)}:${p.y.toFixed(1)}`).join('|');
  if (key === statsKey) return;
  statsKey = key;
  $('people-list').replaceChildren(
    ...people.map((p) => {
      const li = document.createElement('li');
      const name = document.createElement('span');
      name.textContent = `#${p.track_id}`;
      name.style.color = trackColour(p.track_id);
      const where = document.createElement('span');
      const speed = Math.hypot(p.vx, p.vy);
      where.textContent = `${p.x.toFixed(2)}, ${p.y.toFixed(2)} m · ${speed.toFixed(2)} m/s`;
      li.append(name, where);
      return li;
    }),
  );
}

function updateStatus() {
  const el = $('status');
  el.textContent = state.status;
  el.dataset.status = state.status;
  el.title = state.statusDetail || state.status;
  document.body.dataset.status = state.status;
}

function tick(now) {
  const pb = state.playback;
  if (state.mode === 'playback' && pb.playing) {
    if (lastFrameTime !== null) {
      // Wall time × speed; capped so a hidden tab does not jump far.
      const dt = Math.min(0.25, (now - lastFrameTime) / 1000);
      pb.t = Math.min(pb.t1, pb.t + dt * pb.speed);
      pb.people = peopleAt(pb.tracks, pb.t, state.options.trailSeconds);
      if (pb.t >= pb.t1) {
        pb.playing = false;
        updatePlaybackControls();
      }
      updatePlaybackTime();
      dirty = true;
    }
    lastFrameTime = now;
  } else {
    lastFrameTime = null;
  }
  if (dirty) {
    dirty = false;
    draw();
  }
  requestAnimationFrame(tick);
}

function readFragment() {
  const hash = location.hash.startsWith('#') ? location.hash.slice(1) : '';
  const params = new URLSearchParams(hash);
  const token = params.get('token');
  const room = params.get('room');
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  if (room) sessionStorage.setItem(ROOM_KEY, room);
  if (token) {
    // Keep the secret out of the address bar and history; the room may stay.
    params.delete('token');
    const rest = params.toString();
    history.replaceState(null, '', `${location.pathname}${location.search}${rest ? `#${rest}` : ''}`);
  }
  state.token = sessionStorage.getItem(TOKEN_KEY) || '';
  state.roomId = sessionStorage.getItem(ROOM_KEY) || '';
  $('token').value = state.token;
}

function bindControls() {
  $('token-form').addEventListener('submit', (e) => {
    e.preventDefault();
    state.token = $('token').value.trim();
    if (state.token) sessionStorage.setItem(TOKEN_KEY, state.token);
    else sessionStorage.removeItem(TOKEN_KEY);
    start();
  });
  $('room-select').addEventListener('change', (e) => {
    state.roomId = e.target.value;
    start();
  });
  $('session-select').addEventListener('change', (e) => selectSession(e.target.value));
  $('play').addEventListener('click', togglePlay);
  $('speed').addEventListener('change', (e) => {
    const v = Number(e.target.value);
    state.playback.speed = Number.isFinite(v) && v > 0 ? v : 1;
  });
  $('scrubber').addEventListener('input', (e) => {
    const v = Number(e.target.value);
    if (Number.isFinite(v)) seek(state.playback.t0 + v);
  });
  $('trail-seconds').addEventListener('change', (e) => {
    const v = Number(e.target.value);
    if (Number.isFinite(v) && v > 0) state.options.trailSeconds = v;
    if (state.mode === 'playback') seek(state.playback.t);
  });
  const layer = (id, key, after) =>
    $(id).addEventListener('change', (e) => {
      state.options[key] = e.target.checked;
      if (after) after();
      dirty = true;
    });
  layer('layer-trails', 'trails');
  layer('layer-velocity', 'velocity');
  layer('layer-map', 'map');
  layer('layer-points', 'points', () => {
    state.points.clear();
    // The server sends points only when the stream asks for them.
    if (state.roomId && state.token) live.start(state.roomId, { points: state.options.points });
  });
  layer('layer-heatmap', 'heatmap', loadHeatmap);
  layer('layer-calibration', 'calibration', () => {
    if (state.options.calibration && state.roomId && state.token) loadCalibration(roomGeneration);
    else updateCalibrationInfo();
  });

  // Pan by dragging, zoom with the wheel around the cursor, double-click to fit.
  // A draft's vertex under the pointer is dragged; elsewhere a new draft gains a
  // corner and an edited zone's map pans.
  let drag = null;
  canvas.addEventListener('pointerdown', (e) => {
    if (state.draft) {
      const rect = canvas.getBoundingClientRect();
      const sx = e.clientX - rect.left;
      const sy = e.clientY - rect.top;
      const index = vertexAt(state.draft, camera, sx, sy);
      if (index >= 0) {
        vertexDrag = { index, id: e.pointerId };
        canvas.setPointerCapture(e.pointerId);
        return;
      }
      if (state.draft.id === undefined) {
        const [x, y] = camera.toRoom(sx, sy);
        const complete = addDraftPoint(state.draft, x, y);
        updateDraftControls();
        dirty = true;
        if (complete) finishDraft();
        return;
      }
    }
    drag = { x: e.clientX, y: e.clientY, id: e.pointerId };
    canvas.setPointerCapture(e.pointerId);
    canvas.classList.add('dragging');
  });
  canvas.addEventListener('pointermove', (e) => {
    if (vertexDrag && vertexDrag.id === e.pointerId && state.draft) {
      const rect = canvas.getBoundingClientRect();
      const [x, y] = camera.toRoom(e.clientX - rect.left, e.clientY - rect.top);
      moveDraftPoint(state.draft, vertexDrag.index, x, y);
      dirty = true;
      return;
    }
    if (!drag || drag.id !== e.pointerId) return;
    camera.pan(e.clientX - drag.x, e.clientY - drag.y);
    drag.x = e.clientX;
    drag.y = e.clientY;
    dirty = true;
  });
  const endDrag = (e) => {
    if (vertexDrag && vertexDrag.id === e.pointerId) vertexDrag = null;
    if (drag && drag.id === e.pointerId) {
      drag = null;
      canvas.classList.remove('dragging');
    }
  };
  canvas.addEventListener('pointerup', endDrag);
  canvas.addEventListener('pointercancel', endDrag);
  canvas.addEventListener(
    'wheel',
    (e) => {
      e.preventDefault();
      const rect = canvas.getBoundingClientRect();
      const factor = Math.exp(-e.deltaY * (e.deltaMode === 1 ? 0.05 : 0.0015));
      camera.zoomAt(e.clientX - rect.left, e.clientY - rect.top, factor);
      dirty = true;
    },
    { passive: false },
  );
  canvas.addEventListener('dblclick', () => {
    if (!state.draft) fitView();
  });
  $('admin-form').addEventListener('submit', (e) => {
    e.preventDefault();
    state.adminToken = $('admin-token').value.trim();
    renderZoneList();
    updateDraftControls();
  });
  $('draw-zone').addEventListener('click', () => startDraft('polygon'));
  $('draw-line').addEventListener('click', () => startDraft('line'));
  $('finish-zone').addEventListener('click', finishDraft);
  $('cancel-zone').addEventListener('click', cancelDraft);
  const refilter = () => {
    if (state.mode === 'playback' && state.playback.sessionId) loadSessionEvents(state.playback.sessionId);
  };
  $('events-type').addEventListener('change', refilter);
  $('events-zone').addEventListener('change', refilter);
  $('events-more').addEventListener('click', moreSessionEvents);
  window.addEventListener('keydown', (e) => {
    if (e.key === 'Escape' && state.draft) cancelDraft();
    if (e.key === ' ' && e.target === document.body) {
      e.preventDefault();
      togglePlay();
    }
  });
  new ResizeObserver(resizeCanvas).observe(canvas);
  window.addEventListener('hashchange', () => {
    readFragment();
    start();
  });
}

/** What tests (and curious people at the console) read: a live view of the state. */
window.lidarspace = {
  get connected() {
    return state.status === 'live';
  },
  get status() {
    return state.status;
  },
  get mode() {
    return state.mode;
  },
  get room() {
    return state.room;
  },
  get session() {
    return state.mode === 'playback' ? state.playback.sessionId : state.liveSessionId;
  },
  get live_session() {
    return state.liveSessionId;
  },
  get sessions() {
    return state.sessions.map((s) => ({ id: s.id, state: s.state, opened_at: s.opened_at }));
  },
  get sensors() {
    return state.sensors.map((s) => ({ sensor_id: s.sensor_id, pose: s.pose }));
  },
  get people() {
    return displayedPeople().map((p) => ({ track_id: p.track_id, x: p.x, y: p.y, vx: p.vx, vy: p.vy, trail: p.trail ? p.trail.length : 0 }));
  },
  get frames_received() {
    return state.framesReceived;
  },
  get points_received() {
    return state.pointsReceived;
  },
  get map_segments() {
    return displayedSegments().length;
  },
  get playback() {
    const pb = state.playback;
    return { session: pb.sessionId, loading: pb.loading, playing: pb.playing, t: pb.t, t0: pb.t0, t1: pb.t1, speed: pb.speed, tracks: pb.tracks.length };
  },
  get heatmap() {
    const h = state.heatmap;
    if (!h) return null;
    let cells = 0;
    for (const s of h.seconds) if (s > 0) cells++;
    return { session: state.heatmapSessionId, cell_m: h.cellM, nx: h.nx, ny: h.ny, occupied_cells: cells, max_s: h.max, total_s: h.total };
  },
  get calibration() {
    const c = state.calibration;
    return c ? { id: c.id, placements: Array.isArray(c.placements) ? c.placements.length : 0, rms_m: c.rms_m } : null;
  },
  get camera() {
    return { cx: camera.cx, cy: camera.cy, scale: camera.scale };
  },
  get zones() {
    return state.zones.map((z) => {
      const c = state.zoneCounts.get(Number(z.id)) || {};
      return {
        id: z.id, name: z.name, kind: z.kind, points: z.points.length, version: z.version,
        occupancy: c.occupancy ?? 0, entries: c.entries ?? 0, exits: c.exits ?? 0,
        crossings_in: c.crossings_in ?? 0, crossings_out: c.crossings_out ?? 0,
      };
    });
  },
  get zone_events() {
    return state.zoneEvents.length;
  },
  get drafting() {
    const d = state.draft;
    return d ? { kind: d.kind, points: d.points.length, ...(d.id !== undefined ? { id: d.id } : {}) } : null;
  },
  get zone_errors() {
    return state.zoneErrors.map((e) => ({ pointer: e.pointer, detail: e.detail }));
  },
  get session_chart() {
    const c = state.chart;
    if (!c) return null;
    return {
      session: c.sessionId, loading: c.loading, complete: c.complete, points: c.points, t0: c.t0, t1: c.t1,
      zones: c.zones.map((z) => ({ zone_id: z.zone_id, steps: z.steps.length, buckets: z.buckets.length })),
    };
  },
  get session_events() {
    const t = state.sessionEvents;
    if (!t) return null;
    return { session: t.sessionId, type: t.type, zone: t.zone, loading: t.loading, ids: t.events.map((e) => e.id), next_cursor: t.nextCursor };
  },
  /** The page point (CSS pixels, for mouse clicks) of the room point (x, y). */
  pageOf(x, y) {
    const rect = canvas.getBoundingClientRect();
    const [sx, sy] = camera.toScreen(x, y);
    return { x: rect.left + sx, y: rect.top + sy };
  },
  get errors() {
    return state.errors.map((e) => e.message);
  },
};

readFragment();
bindControls();
resizeCanvas();
updateStatus();
requestAnimationFrame(tick);
start();
