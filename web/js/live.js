// The live stream: a single-use ticket from `POST /api/v1/live-tickets`, then a
// WebSocket on the room (following it to each new session) or on one session.
// Reconnects with backoff, asking for a fresh ticket each time, because a
// browser cannot put the bearer token on a WebSocket handshake.

import { ApiError } from './api.js';

/** First and longest wait before reconnecting, milliseconds. */
const RECONNECT_MIN_MS = 500;
const RECONNECT_MAX_MS = 10000;

export class LiveConnection {
  /**
   * @param {import('./api.js').Api} api
   * @param {object} handlers {onStatus(status, detail), onMessage(msg), onError(text)}
   */
  constructor(api, handlers) {
    this.api = api;
    this.handlers = handlers;
    /** The socket in use, or null. */
    this.socket = null;
    /** What to connect to: {roomId, sessionId|null, points: bool}, or null when stopped. */
    this.target = null;
    /** Bumped on each start/stop so callbacks of an older socket are ignored. */
    this.generation = 0;
    this.retryMs = RECONNECT_MIN_MS;
    this.retryTimer = null;
  }

  /** Connects to the room's live stream (or one session's), replacing any previous connection. */
  start(roomId, { sessionId = null, points = false } = {}) {
    this.stop();
    this.target = { roomId, sessionId, points };
    this.retryMs = RECONNECT_MIN_MS;
    this.connect(this.generation);
  }

  stop() {
    this.generation += 1;
    this.target = null;
    if (this.retryTimer !== null) {
      clearTimeout(this.retryTimer);
      this.retryTimer = null;
    }
    if (this.socket) {
      const socket = this.socket;
      this.socket = null;
      socket.onopen = socket.onmessage = socket.onerror = socket.onclose = null;
      // Closing a socket still connecting makes Chromium log an error; let it
      // open and close it then instead.
      if (socket.readyState === WebSocket.CONNECTING) {
        socket.onopen = () => socket.close(1000, 'viewer switched stream');
      } else if (socket.readyState === WebSocket.OPEN) {
        socket.close(1000, 'viewer switched stream');
      }
    }
    this.handlers.onStatus('disconnected', '');
  }

  async connect(generation) {
    const target = this.target;
    if (!target || generation !== this.generation) return;
    this.handlers.onStatus('connecting', 'asking for a live ticket');
    let ticket;
    try {
      const answer = await this.api.liveTicket(target.roomId);
      ticket = answer && typeof answer.ticket === 'string' ? answer.ticket : null;
      if (!ticket) throw new ApiError(0, 'no ticket in the answer', '', '/api/v1/live-tickets');
    } catch (err) {
      if (generation !== this.generation) return;
      this.handlers.onError(`live ticket: ${err.message}`);
      // A bad token will not get better by retrying; wait for a new one.
      if (err instanceof ApiError && (err.status === 401 || err.status === 403 || err.status === 404)) {
        this.handlers.onStatus('error', err.message);
        return;
      }
      this.scheduleRetry(generation);
      return;
    }
    if (generation !== this.generation) return;

    const path = target.sessionId
      ? `/api/v1/sessions/${encodeURIComponent(target.sessionId)}/live`
      : `/api/v1/rooms/${encodeURIComponent(target.roomId)}/live`;
    const params = new URLSearchParams({ ticket });
    if (target.points) params.set('points', 'foreground');
    const scheme = location.protocol === 'https:' ? 'wss:' : 'ws:';
    const url = `${scheme}//${location.host}${path}?${params}`;

    let socket;
    try {
      socket = new WebSocket(url);
    } catch (err) {
      this.handlers.onError(`live socket: ${err.message}`);
      this.scheduleRetry(generation);
      return;
    }
    this.socket = socket;
    socket.onopen = () => {
      if (generation !== this.generation) return;
      this.retryMs = RECONNECT_MIN_MS;
      this.handlers.onStatus('live', path);
    };
    socket.onmessage = (event) => {
      if (generation !== this.generation || typeof event.data !== 'string') return;
      let msg;
      try {
        msg = JSON.parse(event.data);
      } catch {
        this.handlers.onError('live: a message that is not JSON');
        return;
      }
      if (msg && typeof msg === 'object' && typeof msg.type === 'string') this.handlers.onMessage(msg);
    };
    socket.onclose = (event) => {
      if (generation !== this.generation) return;
      this.socket = null;
      const why = event.reason ? `${event.code} ${event.reason}` : `${event.code}`;
      this.handlers.onStatus('reconnecting', `closed (${why})`);
      this.scheduleRetry(generation);
    };
    socket.onerror = () => {
      // onclose follows with the code; nothing to add here.
    };
  }

  scheduleRetry(generation) {
    if (generation !== this.generation || !this.target) return;
    this.handlers.onStatus('reconnecting', `retrying in ${(this.retryMs / 1000).toFixed(1)} s`);
    this.retryTimer = setTimeout(() => {
      this.retryTimer = null;
      this.connect(generation);
    }, this.retryMs);
    this.retryMs = Math.min(RECONNECT_MAX_MS, this.retryMs * 2);
  }
}
