// Zones and counting lines on the map: their drawing with live counts and
// occupancy colouring, and the draft an admin draws by clicking on the map or
// edits by dragging an existing zone's vertices (a draft with the zone's `id`).
// Definitions come from `GET /rooms/{id}/zones`, counts from live `counts`
// messages (`zone_id, occupancy, entries, exits, crossings_in, crossings_out`).

/** Drafts keep at most this many vertices (the server takes up to 256). */
export const MAX_DRAFT_POINTS = 256;
/** A press this close to a draft's vertex drags it, CSS pixels. */
export const VERTEX_GRAB_PX = 10;

/**
 * Fill and stroke of a polygon zone by how full it is: grey when empty, then
 * green to red as occupancy nears capacity (or grows, without a capacity), and
 * red with a thick outline over capacity.
 */
export function occupancyStyle(occupancy, capacity) {
  const n = Number.isFinite(occupancy) ? occupancy : 0;
  if (n <= 0) return { fill: 'rgba(144, 164, 174, 0.10)', stroke: '#90a4ae', width: 1.5 };
  const hasCapacity = Number.isFinite(capacity) && capacity > 0;
  const ratio = hasCapacity ? Math.min(1, n / capacity) : n / (n + 2);
  if (hasCapacity && n > capacity) return { fill: 'rgba(229, 57, 53, 0.40)', stroke: '#ff5252', width: 3 };
  const hue = Math.round(120 * (1 - ratio));
  return { fill: `hsla(${hue}, 80%, 50%, 0.30)`, stroke: `hsl(${hue}, 80%, 60%)`, width: 2 };
}

/** The label of a zone: its name and what it counts now. */
export function zoneLabel(zone, count) {
  const c = count || {};
  if (zone.kind === 'line') return `${zone.name} · in ${c.crossings_in ?? 0} / out ${c.crossings_out ?? 0}`;
  const cap = Number.isFinite(zone.capacity) ? `/${zone.capacity}` : '';
  return `${zone.name} · ${c.occupancy ?? 0}${cap} inside`;
}

/**
 * @param {CanvasRenderingContext2D} ctx
 * @param {import('./view.js').Camera} cam
 * @param {object[]} zones definitions (`id, name, kind, points, capacity`)
 * @param {Map<number, object>} counts newest count per zone id
 * @param {{kind: string, points: number[][]}|null} draft the zone being drawn
 */
export function drawZones(ctx, cam, zones, counts, draft) {
  ctx.save();
  ctx.font = '12px system-ui, sans-serif';
  for (const zone of zones) {
    if (!Array.isArray(zone.points) || zone.points.length < 2) continue;
    // The zone being edited is drawn as the draft.
    if (draft && draft.id !== undefined && Number(draft.id) === Number(zone.id)) continue;
    const count = counts.get(Number(zone.id));
    const screen = zone.points.map(([x, y]) => cam.toScreen(x, y));
    if (zone.kind === 'line') drawLine(ctx, screen);
    else {
      const style = occupancyStyle(count ? count.occupancy : 0, zone.capacity);
      ctx.beginPath();
      screen.forEach(([sx, sy], i) => (i === 0 ? ctx.moveTo(sx, sy) : ctx.lineTo(sx, sy)));
      ctx.closePath();
      ctx.fillStyle = style.fill;
      ctx.fill();
      ctx.strokeStyle = style.stroke;
      ctx.lineWidth = style.width;
      ctx.stroke();
    }
    const [lx, ly] = labelAt(screen);
    const text = zoneLabel(zone, count);
    ctx.fillStyle = 'rgba(17, 21, 28, 0.75)';
    ctx.fillRect(lx - 3, ly - 12, ctx.measureText(text).width + 6, 16);
    ctx.fillStyle = '#eceff1';
    ctx.fillText(text, lx, ly);
  }
  if (draft && draft.points.length > 0) {
    const screen = draft.points.map(([x, y]) => cam.toScreen(x, y));
    ctx.setLineDash([6, 4]);
    ctx.strokeStyle = '#ffd54f';
    ctx.lineWidth = 2;
    ctx.beginPath();
    screen.forEach(([sx, sy], i) => (i === 0 ? ctx.moveTo(sx, sy) : ctx.lineTo(sx, sy)));
    if (draft.kind === 'polygon' && screen.length > 2) ctx.closePath();
    ctx.stroke();
    ctx.setLineDash([]);
    const bad = badVertices(draft.errors);
    screen.forEach(([sx, sy], i) => {
      ctx.fillStyle = bad.has(i) ? '#ff5252' : '#ffd54f';
      ctx.beginPath();
      ctx.arc(sx, sy, draft.id !== undefined ? 6 : 4, 0, 2 * Math.PI);
      ctx.fill();
    });
  }
  ctx.restore();
}

/** A counting line with a small arrow on its "in" (left) side. */
function drawLine(ctx, [[ax, ay], [bx, by]]) {
  ctx.strokeStyle = '#ce93d8';
  ctx.lineWidth = 3;
  ctx.beginPath();
  ctx.moveTo(ax, ay);
  ctx.lineTo(bx, by);
  ctx.stroke();
  const len = Math.hypot(bx - ax, by - ay);
  if (len < 1) return;
  // The room's left normal (-dy, dx) of a→b is (sdy, -sdx) on screen, where y flips.
  const nx = (by - ay) / len;
  const ny = -(bx - ax) / len;
  const mx = (ax + bx) / 2;
  const my = (ay + by) / 2;
  const tip = [mx + nx * 18, my + ny * 18];
  ctx.beginPath();
  ctx.moveTo(mx, my);
  ctx.lineTo(tip[0], tip[1]);
  ctx.stroke();
  ctx.beginPath();
  ctx.arc(tip[0], tip[1], 3, 0, 2 * Math.PI);
  ctx.fillStyle = '#ce93d8';
  ctx.fill();
}

/** Where a zone's label goes: the top-left-most vertex's neighbourhood. */
function labelAt(screen) {
  let best = screen[0];
  for (const p of screen) if (p[1] < best[1] || (p[1] === best[1] && p[0] < best[0])) best = p;
  return [best[0] + 4, best[1] + 16];
}

/** A new draft of `kind` (`polygon` or `line`). */
export function newDraft(kind) {
  return { kind, points: [], errors: [] };
}

/** A draft editing `zone` (a stored definition): its points copied, its id and version kept. */
export function editDraft(zone) {
  return {
    id: zone.id,
    version: zone.version,
    kind: zone.kind,
    points: zone.points.map(([x, y]) => [x, y]),
    errors: [],
  };
}

/** The index of the draft vertex within `radiusPx` of the screen point, the nearest; -1 if none. */
export function vertexAt(draft, cam, sx, sy, radiusPx = VERTEX_GRAB_PX) {
  let best = -1;
  let bestDistance = radiusPx;
  draft.points.forEach(([x, y], i) => {
    const [px, py] = cam.toScreen(x, y);
    const distance = Math.hypot(px - sx, py - sy);
    if (distance <= bestDistance) {
      best = i;
      bestDistance = distance;
    }
  });
  return best;
}

/** Moves vertex `index` of the draft to the room point (x, y). */
export function moveDraftPoint(draft, index, x, y) {
  if (!Number.isFinite(x) || !Number.isFinite(y) || index < 0 || index >= draft.points.length) return;
  draft.points[index] = [round(x), round(y)];
}

/**
 * Which field of the zone form a problem's pointer is about: `name`,
 * `capacity`, `loitering_s` or `points` (also `/points/3/0`); `other` else.
 */
export function fieldOfPointer(pointer) {
  const top = typeof pointer === 'string' ? pointer.split('/')[1] || '' : '';
  return ['name', 'capacity', 'loitering_s', 'points'].includes(top) ? top : 'other';
}

/** The vertex indices that `/points/N...` pointers name. */
function badVertices(errors) {
  const out = new Set();
  for (const e of errors || []) {
    const m = /^\/points\/(\d+)/.exec(e.pointer);
    if (m) out.add(Number(m[1]));
  }
  return out;
}

/**
 * Adds a clicked room point to the draft; returns true when the draft is
 * complete (a line has its two points).
 */
export function addDraftPoint(draft, x, y) {
  if (!Number.isFinite(x) || !Number.isFinite(y) || draft.points.length >= MAX_DRAFT_POINTS) return false;
  draft.points.push([round(x), round(y)]);
  return draft.kind === 'line' && draft.points.length >= 2;
}

/**
 * The body of `POST /rooms/{id}/zones` (or `PUT .../zones/{zone_id}`) for a
 * draft. A capacity or loitering threshold that is not a number is left out
 * (none); any number is sent, so the server says what is wrong with it.
 */
export function draftBody(draft, name, capacity, loiteringS) {
  const body = { name, kind: draft.kind, points: draft.points };
  if (draft.kind === 'polygon' && Number.isFinite(capacity)) body.capacity = capacity;
  if (draft.kind === 'polygon' && Number.isFinite(loiteringS)) body.loitering_s = loiteringS;
  return body;
}

/** Millimetres are plenty for a zone drawn by hand. */
function round(v) {
  return Math.round(v * 1000) / 1000;
}
