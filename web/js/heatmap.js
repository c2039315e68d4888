// Occupancy heatmap of a session: seconds people spent in each grid cell of the
// room, from the stored track points.

/** A step between two points longer than this is a gap and adds no dwell time, seconds. */
const MAX_DWELL_STEP_S = 1.0;

/**
 * @param {{points: {t,x,y}[]}[]} tracks prepared tracks (sorted points)
 * @param {{width_m: number, depth_m: number}} room
 * @param {number} cellM cell edge, metres
 * @returns {{cellM, nx, ny, seconds: Float64Array, max: number, total: number}}
 */
export function occupancy(tracks, room, cellM = 0.1) {
  const width = Number.isFinite(room?.width_m) && room.width_m > 0 ? room.width_m : 1;
  const depth = Number.isFinite(room?.depth_m) && room.depth_m > 0 ? room.depth_m : 1;
  // Bounded so a huge room cannot make a huge array.
  const nx = Math.min(2000, Math.max(1, Math.ceil(width / cellM)));
  const ny = Math.min(2000, Math.max(1, Math.ceil(depth / cellM)));
  const cx = width / nx;
  const cy = depth / ny;
  const seconds = new Float64Array(nx * ny);
  let total = 0;
  for (const track of tracks) {
    const pts = track.points;
    for (let i = 0; i + 1 < pts.length; i++) {
      const a = pts[i];
      const dt = pts[i + 1].t - a.t;
      if (!(dt > 0 && dt <= MAX_DWELL_STEP_S)) continue;
      const ix = Math.floor(a.x / cx);
      const iy = Math.floor(a.y / cy);
      if (ix < 0 || iy < 0 || ix >= nx || iy >= ny) continue;
      seconds[iy * nx + ix] += dt;
      total += dt;
    }
  }
  let max = 0;
  for (const s of seconds) if (s > max) max = s;
  return { cellM, nx, ny, cellX: cx, cellY: cy, seconds, max, total };
}

/** The heatmap as an image, one pixel per cell, row 0 at the room's far (top) edge. */
export function heatmapImage(grid) {
  const canvas = document.createElement('canvas');
  canvas.width = grid.nx;
  canvas.height = grid.ny;
  const ctx = canvas.getContext('2d');
  const image = ctx.createImageData(grid.nx, grid.ny);
  // Square root so short visits still show next to where people stood still.
  const norm = grid.max > 0 ? 1 / Math.sqrt(grid.max) : 0;
  for (let iy = 0; iy < grid.ny; iy++) {
    const row = grid.ny - 1 - iy;
    for (let ix = 0; ix < grid.nx; ix++) {
      const s = grid.seconds[iy * grid.nx + ix];
      const o = (row * grid.nx + ix) * 4;
      if (s <= 0) {
        image.data[o + 3] = 0;
        continue;
      }
      const [r, g, b] = ramp(Math.sqrt(s) * norm);
      image.data[o] = r;
      image.data[o + 1] = g;
      image.data[o + 2] = b;
      image.data[o + 3] = 200;
    }
  }
  ctx.putImageData(image, 0, 0);
  return canvas;
}

/** Dark blue → cyan → yellow → red for v in [0, 1]. */
export function ramp(v) {
  const stops = [
    [0.0, 30, 40, 140],
    [0.35, 0, 180, 220],
    [0.7, 250, 220, 40],
    [1.0, 230, 40, 30],
  ];
  const t = Math.min(1, Math.max(0, v));
  for (let i = 1; i < stops.length; i++) {
    if (t <= stops[i][0]) {
      const [t0, r0, g0, b0] = stops[i - 1];
      const [t1, r1, g1, b1] = stops[i];
      const f = (t - t0) / (t1 - t0);
      return [r0 + f * (r1 - r0), g0 + f * (g1 - g0), b0 + f * (b1 - b0)].map(Math.round);
    }
  }
  return [230, 40, 30];
}
