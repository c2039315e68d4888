// Draws one picture of the room: outline, grid, heatmap, sensors with their
// fields of view, the line map, foreground points, people with trails and
// velocity arrows, calibration rod placements, zones and counting lines with
// their counts, and a scale bar.

import { drawZones } from './zones.js';

/** Drawn radius of a person, metres (about a torso). */
const PERSON_RADIUS_M = 0.22;
/** A velocity arrow shows where the person would be after this long, seconds. */
const ARROW_SECONDS = 1.0;
/** Radius of the bright near part of a sensor's field-of-view wedge, metres. */
const FOV_NEAR_M = 0.4;

const SENSOR_COLOURS = ['#4fc3f7', '#ffb74d', '#aed581', '#f06292', '#ba68c8', '#4db6ac', '#fff176', '#90a4ae'];

/** A stable colour for a track id. */
export function trackColour(trackId) {
  let h = 0;
  const s = String(trackId);
  for (let i = 0; i < s.length; i++) h = (h * 31 + s.charCodeAt(i)) >>> 0;
  // Golden-angle steps keep consecutive ids apart in hue.
  const hue = (h * 137.508) % 360;
  return `hsl(${hue.toFixed(0)}, 85%, 62%)`;
}

export function sensorColour(index) {
  return SENSOR_COLOURS[index % SENSOR_COLOURS.length];
}

/**
 * @param {CanvasRenderingContext2D} ctx already scaled to CSS pixels
 * @param {import('./view.js').Camera} cam
 * @param {object} scene
 */
export function drawScene(ctx, cam, scene) {
  const { width, height } = cam;
  ctx.fillStyle = '#11151c';
  ctx.fillRect(0, 0, width, height);

  const room = scene.room;
  const roomW = finiteOr(room?.width_m, 0);
  const roomD = finiteOr(room?.depth_m, 0);

  drawGrid(ctx, cam);

  if (scene.options.heatmap && scene.heatmap && roomW > 0 && roomD > 0) {
    const [x0, y0] = cam.toScreen(0, roomD);
    const [x1, y1] = cam.toScreen(roomW, 0);
    ctx.save();
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(scene.heatmap, x0, y0, x1 - x0, y1 - y0);
    ctx.restore();
  }

  if (roomW > 0 && roomD > 0) {
    const [x0, y0] = cam.toScreen(0, roomD);
    // Dimmer than the line map, so measured walls stand out from the declared room.
    ctx.strokeStyle = '#6b7788';
    ctx.lineWidth = 1.5;
    ctx.strokeRect(x0, y0, roomW * cam.scale, roomD * cam.scale);
  }
  drawAxes(ctx, cam);

  scene.sensors.forEach((sensor, i) => drawSensorFov(ctx, cam, sensor, sensorColour(i), roomW, roomD));

  drawSegments(ctx, cam, scene.segments);

  if (scene.zones) drawZones(ctx, cam, scene.zones, scene.zoneCounts || new Map(), scene.zoneDraft || null);

  if (scene.options.points) {
    scene.sensors.forEach((sensor, i) => {
      const pts = scene.points.get(sensor.sensor_id);
      if (pts) drawPoints(ctx, cam, pts.xy, sensorColour(i));
    });
    // Points from sensors the viewer does not know (yet).
    for (const [id, pts] of scene.points) {
      if (!scene.sensors.some((s) => s.sensor_id === id)) drawPoints(ctx, cam, pts.xy, '#eeeeee');
    }
  }

  scene.sensors.forEach((sensor, i) => drawSensorBody(ctx, cam, sensor, sensorColour(i)));

  if (scene.options.calibration && scene.calibration) drawCalibration(ctx, cam, scene.calibration, scene.sensors);

  if (scene.options.trails) for (const p of scene.people) drawTrail(ctx, cam, p.trail, trackColour(p.track_id));
  for (const p of scene.people) drawPerson(ctx, cam, p, scene.options.velocity);

  drawScaleBar(ctx, cam);
}

function finiteOr(v, fallback) {
  return Number.isFinite(v) ? v : fallback;
}

function drawGrid(ctx, cam) {
  // 1 m lines, or 5 m / 10 m when zoomed far out.
  let step = 1;
  while (step * cam.scale < 25) step *= step === 1 ? 5 : 2;
  const [rx0, ry1] = cam.toRoom(0, 0);
  const [rx1, ry0] = cam.toRoom(cam.width, cam.height);
  ctx.strokeStyle = 'rgba(255,255,255,0.05)';
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let x = Math.ceil(rx0 / step) * step; x <= rx1; x += step) {
    const [sx] = cam.toScreen(x, 0);
    ctx.moveTo(Math.round(sx) + 0.5, 0);
    ctx.lineTo(Math.round(sx) + 0.5, cam.height);
  }
  for (let y = Math.ceil(ry0 / step) * step; y <= ry1; y += step) {
    const [, sy] = cam.toScreen(0, y);
    ctx.moveTo(0, Math.round(sy) + 0.5);
    ctx.lineTo(cam.width, Math.round(sy) + 0.5);
  }
  ctx.stroke();
}

function drawAxes(ctx, cam) {
  const [ox, oy] = cam.toScreen(0, 0);
  const len = 28;
  arrow(ctx, ox, oy, ox + len, oy, '#e57373', 2);
  arrow(ctx, ox, oy, ox, oy - len, '#81c784', 2);
  ctx.font = '11px system-ui, sans-serif';
  ctx.fillStyle = '#e57373';
  ctx.fillText('x', ox + len + 3, oy + 4);
  ctx.fillStyle = '#81c784';
  ctx.fillText('y', ox - 3, oy - len - 4);
}

function sensorPose(sensor) {
  const pose = sensor && sensor.pose;
  if (!pose || !Number.isFinite(pose.x) || !Number.isFinite(pose.y) || !Number.isFinite(pose.theta)) return null;
  return pose;
}

function drawSensorFov(ctx, cam, sensor, colour, roomW, roomD) {
  const pose = sensorPose(sensor);
  if (!pose) return;
  const amin = finiteOr(sensor.angle_min, -Math.PI);
  const amax = finiteOr(sensor.angle_max, Math.PI);
  const [sx, sy] = cam.toScreen(pose.x, pose.y);
  // Screen y is down, so a room angle a is -a on screen and counter-clockwise
  // in the room is anticlockwise on the canvas.
  const a0 = -(pose.theta + amin);
  const a1 = -(pose.theta + amax);
  const rangeMax = finiteOr(sensor.range_max, 30);
  const far = roomW > 0 && roomD > 0 ? Math.min(rangeMax, Math.hypot(roomW, roomD) + 1) : Math.min(rangeMax, 10);

  ctx.save();
  if (roomW > 0 && roomD > 0) {
    // The far part of the wedge only inside the room, where it means something.
    const [x0, y0] = cam.toScreen(0, roomD);
    ctx.beginPath();
    ctx.rect(x0, y0, roomW * cam.scale, roomD * cam.scale);
    ctx.clip();
  }
  ctx.globalAlpha = 0.045;
  ctx.fillStyle = colour;
  wedge(ctx, sx, sy, far * cam.scale, a0, a1);
  ctx.fill();
  // The edges of the field of view, out to where the room ends.
  ctx.globalAlpha = 0.45;
  ctx.strokeStyle = colour;
  ctx.lineWidth = 1;
  ctx.setLineDash([6, 5]);
  ctx.beginPath();
  for (const a of [a0, a1]) {
    ctx.moveTo(sx, sy);
    ctx.lineTo(sx + Math.cos(a) * far * cam.scale, sy + Math.sin(a) * far * cam.scale);
  }
  ctx.stroke();
  ctx.setLineDash([]);
  ctx.restore();

  ctx.save();
  ctx.globalAlpha = 0.3;
  ctx.fillStyle = colour;
  wedge(ctx, sx, sy, FOV_NEAR_M * cam.scale, a0, a1);
  ctx.fill();
  ctx.globalAlpha = 0.9;
  ctx.strokeStyle = colour;
  ctx.lineWidth = 1;
  ctx.stroke();
  ctx.restore();
}

function wedge(ctx, sx, sy, r, a0, a1) {
  ctx.beginPath();
  ctx.moveTo(sx, sy);
  ctx.arc(sx, sy, r, a0, a1, true);
  ctx.closePath();
}

function drawSensorBody(ctx, cam, sensor, colour) {
  const pose = sensorPose(sensor);
  if (!pose) return;
  const [sx, sy] = cam.toScreen(pose.x, pose.y);
  ctx.fillStyle = colour;
  ctx.strokeStyle = '#11151c';
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(sx, sy, 6, 0, 2 * Math.PI);
  ctx.fill();
  ctx.stroke();
  const fx = sx + Math.cos(-pose.theta) * 14;
  const fy = sy + Math.sin(-pose.theta) * 14;
  ctx.strokeStyle = colour;
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(sx, sy);
  ctx.lineTo(fx, fy);
  ctx.stroke();
  if (sensor.down) {
    // Declared down by the server (its live `sensor` message): a red ring and badge.
    ctx.strokeStyle = '#ff4d4d';
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.arc(sx, sy, 11, 0, 2 * Math.PI);
    ctx.stroke();
    label(ctx, `${sensor.sensor_id} down`, sx + 9, sy + 16, '#ff4d4d');
    return;
  }
  if (sensor.bump) {
    // Bumped (the live `sensor_bump` message): an orange ring and the estimated offset.
    const b = sensor.bump;
    const cm = (Math.hypot(b.dx, b.dy) * 100).toFixed(1);
    const deg = ((b.dtheta * 180) / Math.PI).toFixed(1);
    ctx.strokeStyle = '#ff9f1a';
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.arc(sx, sy, 11, 0, 2 * Math.PI);
    ctx.stroke();
    label(ctx, `${sensor.sensor_id} bumped ${cm} cm ${deg}°`, sx + 9, sy + 16, '#ff9f1a');
    return;
  }
  label(ctx, sensor.sensor_id, sx + 9, sy + 16, colour);
}

function drawSegments(ctx, cam, segments) {
  if (!segments || segments.length === 0) return;
  ctx.strokeStyle = '#f5f5f5';
  ctx.lineWidth = 3;
  ctx.lineCap = 'round';
  ctx.beginPath();
  for (const s of segments) {
    if (!(Number.isFinite(s.x1) && Number.isFinite(s.y1) && Number.isFinite(s.x2) && Number.isFinite(s.y2))) continue;
    const [x1, y1] = cam.toScreen(s.x1, s.y1);
    const [x2, y2] = cam.toScreen(s.x2, s.y2);
    ctx.moveTo(x1, y1);
    ctx.lineTo(x2, y2);
  }
  ctx.stroke();
  ctx.lineCap = 'butt';
}

function drawPoints(ctx, cam, xy, colour) {
  if (!Array.isArray(xy)) return;
  ctx.fillStyle = colour;
  const size = cam.scale > 150 ? 3 : 2;
  for (let i = 0; i + 1 < xy.length; i += 2) {
    const x = xy[i];
    const y = xy[i + 1];
    if (!Number.isFinite(x) || !Number.isFinite(y)) continue;
    const [sx, sy] = cam.toScreen(x, y);
    ctx.fillRect(sx - size / 2, sy - size / 2, size, size);
  }
}

function drawTrail(ctx, cam, trail, colour) {
  if (!trail || trail.length < 2) return;
  ctx.save();
  ctx.strokeStyle = colour;
  ctx.lineWidth = 2;
  ctx.lineJoin = 'round';
  // Older parts fainter: draw in a few chunks of rising alpha.
  const chunks = 6;
  const n = trail.length;
  for (let c = 0; c < chunks; c++) {
    const from = Math.floor((c * (n - 1)) / chunks);
    const to = Math.floor(((c + 1) * (n - 1)) / chunks);
    if (to <= from) continue;
    ctx.globalAlpha = 0.15 + (0.7 * (c + 1)) / chunks;
    ctx.beginPath();
    for (let i = from; i <= to; i++) {
      const [sx, sy] = cam.toScreen(trail[i].x, trail[i].y);
      if (i === from) ctx.moveTo(sx, sy);
      else ctx.lineTo(sx, sy);
    }
    ctx.stroke();
  }
  ctx.restore();
}

function drawPerson(ctx, cam, p, withVelocity) {
  if (!Number.isFinite(p.x) || !Number.isFinite(p.y)) return;
  const colour = trackColour(p.track_id);
  const [sx, sy] = cam.toScreen(p.x, p.y);
  const r = Math.max(5, PERSON_RADIUS_M * cam.scale);
  ctx.save();
  ctx.globalAlpha = 0.3;
  ctx.fillStyle = colour;
  ctx.beginPath();
  ctx.arc(sx, sy, r, 0, 2 * Math.PI);
  ctx.fill();
  ctx.restore();
  ctx.strokeStyle = colour;
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(sx, sy, r, 0, 2 * Math.PI);
  ctx.stroke();
  ctx.fillStyle = colour;
  ctx.beginPath();
  ctx.arc(sx, sy, 3, 0, 2 * Math.PI);
  ctx.fill();
  if (withVelocity && Number.isFinite(p.vx) && Number.isFinite(p.vy) && Math.hypot(p.vx, p.vy) > 0.05) {
    const [ex, ey] = cam.toScreen(p.x + p.vx * ARROW_SECONDS, p.y + p.vy * ARROW_SECONDS);
    arrow(ctx, sx, sy, ex, ey, colour, 2);
  }
  label(ctx, `#${p.track_id}`, sx + r + 3, sy - r - 2, colour);
}

function drawCalibration(ctx, cam, calibration, sensors) {
  const placements = Array.isArray(calibration.placements) ? calibration.placements : [];
  placements.forEach((placement, i) => {
    const pos = placement && (placement.position || placement);
    if (!pos || !Number.isFinite(pos.x) || !Number.isFinite(pos.y)) return;
    const [sx, sy] = cam.toScreen(pos.x, pos.y);
    ctx.strokeStyle = '#ffd54f';
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(sx - 7, sy - 7);
    ctx.lineTo(sx + 7, sy + 7);
    ctx.moveTo(sx - 7, sy + 7);
    ctx.lineTo(sx + 7, sy - 7);
    ctx.stroke();
    ctx.beginPath();
    ctx.arc(sx, sy, 10, 0, 2 * Math.PI);
    ctx.stroke();
    label(ctx, `rod ${i + 1}`, sx + 12, sy - 8, '#ffd54f');
  });
  const poses = calibration.poses && typeof calibration.poses === 'object' ? calibration.poses : {};
  for (const [id, pose] of Object.entries(poses)) {
    if (!pose || !Number.isFinite(pose.x) || !Number.isFinite(pose.y)) continue;
    const [sx, sy] = cam.toScreen(pose.x, pose.y);
    ctx.strokeStyle = '#ffd54f';
    ctx.lineWidth = 1;
    ctx.setLineDash([3, 3]);
    ctx.beginPath();
    ctx.arc(sx, sy, 11, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.setLineDash([]);
    const known = sensors.some((s) => s.sensor_id === id);
    const residual = Number.isFinite(pose.residual_m) ? `${(pose.residual_m * 1000).toFixed(1)} mm` : '';
    const seen = Number.isFinite(pose.placements_seen) ? ` · ${pose.placements_seen} seen` : '';
    label(ctx, `${known ? '' : `${id} `}res ${residual}${seen}`, sx + 9, sy + 30, '#ffd54f');
  }
}

function drawScaleBar(ctx, cam) {
  // The largest of 1-2-5 × 10^k metres that fits in 120 px.
  const target = 120 / cam.scale;
  const pow = Math.pow(10, Math.floor(Math.log10(target)));
  let len = pow;
  for (const m of [1, 2, 5, 10]) if (m * pow <= target) len = m * pow;
  const px = len * cam.scale;
  const x = 16;
  const y = cam.height - 18;
  ctx.strokeStyle = '#c8d0dc';
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(x, y - 5);
  ctx.lineTo(x, y);
  ctx.lineTo(x + px, y);
  ctx.lineTo(x + px, y - 5);
  ctx.stroke();
  ctx.fillStyle = '#c8d0dc';
  ctx.font = '11px system-ui, sans-serif';
  ctx.fillText(len >= 1 ? `${len} m` : `${Math.round(len * 100)} cm`, x + px + 6, y + 3);
}

function arrow(ctx, x0, y0, x1, y1, colour, width) {
  const dx = x1 - x0;
  const dy = y1 - y0;
  const len = Math.hypot(dx, dy);
  if (!(len > 1)) return;
  const ux = dx / len;
  const uy = dy / len;
  const head = Math.min(9, len * 0.5);
  ctx.strokeStyle = colour;
  ctx.fillStyle = colour;
  ctx.lineWidth = width;
  ctx.beginPath();
  ctx.moveTo(x0, y0);
  ctx.lineTo(x1 - ux * head * 0.8, y1 - uy * head * 0.8);
  ctx.stroke();
  ctx.beginPath();
  ctx.moveTo(x1, y1);
  ctx.lineTo(x1 - ux * head - uy * head * 0.5, y1 - uy * head + ux * head * 0.5);
  ctx.lineTo(x1 - ux * head + uy * head * 0.5, y1 - uy * head - ux * head * 0.5);
  ctx.closePath();
  ctx.fill();
}

function label(ctx, text, x, y, colour) {
  ctx.font = '12px system-ui, sans-serif';
  ctx.lineWidth = 3;
  ctx.strokeStyle = 'rgba(17,21,28,0.85)';
  ctx.strokeText(text, x, y);
  ctx.fillStyle = colour;
  ctx.fillText(text, x, y);
}
