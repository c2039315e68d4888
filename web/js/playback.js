// Playback of a session's stored tracks: where each person was at scan time t,
// how fast they moved, and the trail behind them.

/** A time step between two stored points longer than this is a gap, not motion, seconds. */
const MAX_STEP_S = 2.0;

/**
 * Cleans the tracks of `GET /sessions/{id}/tracks`: drops non-finite points,
 * merges pieces of one track_id (a page may end inside a track), sorts by t.
 * @returns {{tracks: {track_id, points: {t,x,y}[]}[], t0: number, t1: number}}
 */
export function prepareTracks(rawTracks) {
  const byId = new Map();
  for (const raw of Array.isArray(rawTracks) ? rawTracks : []) {
    if (!raw || typeof raw !== 'object') continue;
    const id = raw.track_id;
    if (id === undefined || id === null) continue;
    const key = String(id);
    let entry = byId.get(key);
    if (!entry) {
      entry = { track_id: id, points: [] };
      byId.set(key, entry);
    }
    for (const p of Array.isArray(raw.points) ? raw.points : []) {
      if (p && Number.isFinite(p.t) && Number.isFinite(p.x) && Number.isFinite(p.y)) {
        entry.points.push({ t: p.t, x: p.x, y: p.y });
      }
    }
  }
  const tracks = [];
  let t0 = Infinity;
  let t1 = -Infinity;
  for (const entry of byId.values()) {
    if (entry.points.length === 0) continue;
    entry.points.sort((a, b) => a.t - b.t);
    t0 = Math.min(t0, entry.points[0].t);
    t1 = Math.max(t1, entry.points[entry.points.length - 1].t);
    tracks.push(entry);
  }
  if (tracks.length === 0) return { tracks, t0: 0, t1: 0 };
  return { tracks, t0, t1 };
}

/** Index of the last point with p.t <= t, or -1 when t is before the first. */
function lastAtOrBefore(points, t) {
  let lo = 0;
  let hi = points.length - 1;
  if (hi < 0 || points[0].t > t) return -1;
  while (lo < hi) {
    const mid = (lo + hi + 1) >> 1;
    if (points[mid].t <= t) lo = mid;
    else hi = mid - 1;
  }
  return lo;
}

/** Half-width of the time window a playback velocity is measured over, seconds (steadier than one step). */
const VELOCITY_HALF_WINDOW_S = 0.25;

/** Position on the track at time t (linear between points, t clamped to the track). */
function positionAt(points, t) {
  const n = points.length;
  if (t <= points[0].t) return points[0];
  if (t >= points[n - 1].t) return points[n - 1];
  const i = lastAtOrBefore(points, t);
  const a = points[i];
  const b = points[i + 1];
  const f = b.t > a.t ? (t - a.t) / (b.t - a.t) : 0;
  return { t, x: a.x + f * (b.x - a.x), y: a.y + f * (b.y - a.y) };
}

/**
 * The people at scan time t: position (linear between stored points), velocity
 * (over a short window around t, so one noisy step does not make a long arrow)
 * and the trail of the last `trailSeconds`.
 * @returns {{track_id, x, y, vx, vy, trail: {t,x,y}[]}[]}
 */
export function peopleAt(tracks, t, trailSeconds) {
  const people = [];
  for (const track of tracks) {
    const pts = track.points;
    const n = pts.length;
    if (n === 0 || t < pts[0].t || t > pts[n - 1].t) continue;
    const i = lastAtOrBefore(pts, t);
    if (i < 0) continue;
    // Inside a gap of the track nobody was seen there.
    if (i + 1 < n && pts[i + 1].t - pts[i].t > MAX_STEP_S) continue;
    const here = positionAt(pts, t);
    const ta = Math.max(pts[0].t, t - VELOCITY_HALF_WINDOW_S);
    const tb = Math.min(pts[n - 1].t, t + VELOCITY_HALF_WINDOW_S);
    let vx = 0;
    let vy = 0;
    if (tb - ta > 1e-3) {
      const a = positionAt(pts, ta);
      const b = positionAt(pts, tb);
      vx = (b.x - a.x) / (tb - ta);
      vy = (b.y - a.y) / (tb - ta);
    }
    const trail = [];
    const from = t - trailSeconds;
    for (let j = i; j >= 0 && pts[j].t >= from; j--) trail.push(pts[j]);
    trail.reverse();
    trail.push({ t, x: here.x, y: here.y });
    people.push({ track_id: track.track_id, x: here.x, y: here.y, vx, vy, trail });
  }
  return people;
}
