// A played-back session's occupancy per zone over time, drawn on a small
// canvas: a step line per zone from the session's stored `enter`/`exit`
// events (exact, this session only), and the zone's per-minute mean and
// maximum from `GET .../zones/{zone_id}/stats` (over every session of the room
// in that minute) as flat dashes and ticks behind it.

/** Colours of the zones' lines, in zone order. */
export const ZONE_COLOURS = ['#4fc3f7', '#ffb74d', '#81c784', '#f06292', '#ba68c8', '#fff176', '#4db6ac', '#e57373'];

/**
 * Occupancy of each zone over [t0, t1] from its enter and exit events (in
 * stamp order, as the API sends them): per zone id, the steps
 * `[[t, people inside from t on], ...]`, starting at t0 with 0 and ending at
 * t1. A zone defined during the session has its people enter with cause
 * `defined`, so 0 before is right; should events be missing (pruned by the
 * per-session cap) the count never goes below 0.
 */
export function occupancySeries(events, t0, t1) {
  const series = new Map();
  for (const e of events || []) {
    if (!e || (e.type !== 'enter' && e.type !== 'exit') || !Number.isFinite(e.stamp) || !Number.isFinite(e.zone_id)) continue;
    let steps = series.get(e.zone_id);
    if (!steps) {
      steps = [[t0, 0]];
      series.set(e.zone_id, steps);
    }
    const last = steps[steps.length - 1];
    const n = Math.max(0, last[1] + (e.type === 'enter' ? 1 : -1));
    // Events of one frame share its stamp: one step for them all.
    if (e.stamp <= last[0]) last[1] = n;
    else steps.push([e.stamp, n]);
  }
  for (const steps of series.values()) {
    const last = steps[steps.length - 1];
    if (last[0] < t1) steps.push([t1, last[1]]);
  }
  return series;
}

/**
 * Draws the chart. `zones`: `[{zone_id, name, steps, buckets, bucket_s}]`;
 * `cursor`: the playback time or null. Returns the number of points drawn
 * (steps and buckets), which the page exposes for tests.
 */
export function drawOccupancyChart(ctx, width, height, zones, t0, t1, cursor) {
  ctx.clearRect(0, 0, width, height);
  const left = 24;
  const right = 6;
  const top = 6;
  const bottom = 16;
  const w = width - left - right;
  const h = height - top - bottom;
  const span = t1 > t0 ? t1 - t0 : 1;
  let yMax = 1;
  for (const z of zones) {
    for (const [, n] of z.steps) yMax = Math.max(yMax, n);
    for (const b of z.buckets) if (Number.isFinite(b.occupancy_max)) yMax = Math.max(yMax, b.occupancy_max);
  }
  const xOf = (t) => left + ((Math.min(t1, Math.max(t0, t)) - t0) / span) * w;
  const yOf = (n) => top + h - (n / yMax) * h;
  ctx.save();
  ctx.font = '10px system-ui, sans-serif';
  ctx.strokeStyle = '#2c3542';
  ctx.fillStyle = '#8793a3';
  ctx.lineWidth = 1;
  const yStep = Math.max(1, Math.ceil(yMax / 4));
  for (let n = 0; n <= yMax; n += yStep) {
    ctx.beginPath();
    ctx.moveTo(left, yOf(n) + 0.5);
    ctx.lineTo(left + w, yOf(n) + 0.5);
    ctx.stroke();
    ctx.fillText(String(n), 4, yOf(n) + 3);
  }
  ctx.fillText('0 s', left, height - 4);
  const end = `${span.toFixed(0)} s`;
  ctx.fillText(end, left + w - ctx.measureText(end).width, height - 4);
  let points = 0;
  zones.forEach((z, i) => {
    const colour = ZONE_COLOURS[i % ZONE_COLOURS.length];
    // Per-minute stats: the mean as a dash across the bucket, the maximum as a tick.
    ctx.globalAlpha = 0.5;
    ctx.strokeStyle = colour;
    ctx.setLineDash([3, 3]);
    for (const b of z.buckets) {
      if (!Number.isFinite(b.start) || !Number.isFinite(b.occupancy_mean)) continue;
      const xa = xOf(b.start);
      const xb = xOf(b.start + z.bucket_s);
      ctx.beginPath();
      ctx.moveTo(xa, yOf(b.occupancy_mean));
      ctx.lineTo(xb, yOf(b.occupancy_mean));
      ctx.stroke();
      if (Number.isFinite(b.occupancy_max)) ctx.fillRect((xa + xb) / 2 - 1, yOf(b.occupancy_max) - 1, 3, 3);
      points += 1;
    }
    ctx.setLineDash([]);
    ctx.globalAlpha = 1;
    if (z.steps.length > 0) {
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      z.steps.forEach(([t, n], k) => {
        if (k === 0) ctx.moveTo(xOf(t), yOf(n));
        else {
          ctx.lineTo(xOf(t), yOf(z.steps[k - 1][1]));
          ctx.lineTo(xOf(t), yOf(n));
        }
      });
      ctx.stroke();
      points += z.steps.length;
    }
  });
  if (Number.isFinite(cursor)) {
    ctx.strokeStyle = '#eceff1';
    ctx.globalAlpha = 0.6;
    ctx.beginPath();
    ctx.moveTo(xOf(cursor) + 0.5, top);
    ctx.lineTo(xOf(cursor) + 0.5, top + h);
    ctx.stroke();
  }
  ctx.restore();
  return points;
}
