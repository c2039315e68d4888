// Unit tests of the viewer's pure modules (no DOM): playback interpolation,
// the occupancy grid, the camera, the answer normalisation, zone editing and
// the session's occupancy series.

import { describe, it } from 'node:test';
import assert from 'node:assert/strict';
import { prepareTracks, peopleAt } from '../../web/js/playback.js';
import { occupancy, ramp } from '../../web/js/heatmap.js';
import { Camera } from '../../web/js/view.js';
import { fieldErrors, listOf, normalizeSensors } from '../../web/js/api.js';
import { draftBody, editDraft, fieldOfPointer, moveDraftPoint, vertexAt } from '../../web/js/zones.js';
import { occupancySeries } from '../../web/js/chart.js';

const near = (a, b, eps = 1e-9) => Math.abs(a - b) <= eps;

describe('playback', () => {
  it('merges pieces of one track split across pages and sorts its points', () => {
    const { tracks, t0, t1 } = prepareTracks([
      { track_id: 7, points: [{ t: 12, x: 2, y: 0 }, { t: 11, x: 1, y: 0 }] },
      { track_id: 8, points: [{ t: 10.5, x: 5, y: 5 }] },
      { track_id: 7, points: [{ t: 10, x: 0, y: 0 }] },
    ]);
    assert.equal(tracks.length, 2);
    const seven = tracks.find((t) => t.track_id === 7);
    assert.deepEqual(seven.points.map((p) => p.t), [10, 11, 12]);
    assert.equal(t0, 10);
    assert.equal(t1, 12);
  });

  it('drops non-finite points and empty tracks, and survives junk', () => {
    const { tracks, t0, t1 } = prepareTracks([
      null,
      { track_id: 1, points: [{ t: NaN, x: 0, y: 0 }, { t: 1, x: Infinity, y: 0 }, { t: 2, x: 0, y: null }] },
      { points: [{ t: 1, x: 1, y: 1 }] },
      { track_id: 2, points: 'nope' },
    ]);
    assert.deepEqual(tracks, []);
    assert.equal(t0, 0);
    assert.equal(t1, 0);
    assert.deepEqual(prepareTracks(undefined).tracks, []);
  });

  it('interpolates position and gives the velocity between stored points', () => {
    const { tracks } = prepareTracks([{ track_id: 3, points: [{ t: 0, x: 0, y: 0 }, { t: 1, x: 1, y: 2 }, { t: 2, x: 1, y: 2 }] }]);
    const [p] = peopleAt(tracks, 0.25, 5);
    assert.ok(near(p.x, 0.25) && near(p.y, 0.5));
    assert.ok(near(p.vx, 1) && near(p.vy, 2));
    // Standing still in the second interval.
    const [q] = peopleAt(tracks, 1.5, 5);
    assert.ok(near(q.x, 1) && near(q.y, 2) && near(q.vx, 0) && near(q.vy, 0));
    // At the last point the velocity is that of the last step.
    const [r] = peopleAt(tracks, 2, 5);
    assert.ok(near(r.x, 1) && near(r.vx, 0));
  });

  it('measures velocity over a window, so one jumpy last step gives no long arrow', () => {
    const points = [];
    for (let i = 0; i <= 20; i++) points.push({ t: i * 0.05, x: i * 0.05, y: 0 });
    points.push({ t: 1.001, x: 1.05, y: 0 });
    const { tracks } = prepareTracks([{ track_id: 1, points }]);
    const [p] = peopleAt(tracks, 1.001, 5);
    assert.ok(p.vx > 0.9 && p.vx < 1.3, `vx ${p.vx}`);
    const [q] = peopleAt(tracks, 0.5, 5);
    assert.ok(near(q.vx, 1, 1e-6) && near(q.vy, 0), `vx ${q.vx}`);
  });

  it('shows nobody before a track starts, after it ends, or inside a long gap', () => {
    const { tracks } = prepareTracks([{ track_id: 1, points: [{ t: 10, x: 0, y: 0 }, { t: 11, x: 1, y: 0 }, { t: 20, x: 2, y: 0 }] }]);
    assert.equal(peopleAt(tracks, 9.99, 5).length, 0);
    assert.equal(peopleAt(tracks, 20.01, 5).length, 0);
    assert.equal(peopleAt(tracks, 15, 5).length, 0);
    assert.equal(peopleAt(tracks, 10.5, 5).length, 1);
  });

  it('trails hold the last seconds ending at the current position', () => {
    const points = [];
    for (let i = 0; i <= 100; i++) points.push({ t: i * 0.1, x: i * 0.1, y: 0 });
    const { tracks } = prepareTracks([{ track_id: 'a', points }]);
    const [p] = peopleAt(tracks, 5.05, 2);
    const trail = p.trail;
    assert.ok(trail[0].t >= 3.05 - 1e-9, `trail starts at ${trail[0].t}`);
    assert.ok(trail[0].t < 3.2);
    const last = trail[trail.length - 1];
    assert.ok(near(last.t, 5.05) && near(last.x, p.x));
    for (let i = 1; i < trail.length; i++) assert.ok(trail[i].t >= trail[i - 1].t);
  });
});

describe('occupancy heatmap', () => {
  it('puts dwell time in 10 cm cells and ignores gaps and points outside the room', () => {
    const room = { width_m: 2, depth_m: 1 };
    const { tracks } = prepareTracks([
      {
        track_id: 1,
        points: [
          { t: 0, x: 0.05, y: 0.05 },
          { t: 0.5, x: 0.05, y: 0.05 },
          { t: 1.0, x: 1.55, y: 0.95 },
          { t: 5.0, x: 1.55, y: 0.95 }, // 4 s gap: no dwell
          { t: 5.1, x: -3, y: 0.5 },
          { t: 5.2, x: -3, y: 0.5 },
        ],
      },
    ]);
    const grid = occupancy(tracks, room, 0.1);
    assert.equal(grid.nx, 20);
    assert.equal(grid.ny, 10);
    assert.ok(near(grid.seconds[0], 1.0), `cell (0,0): ${grid.seconds[0]}`);
    // 1.0 → 5.0 is a gap and adds nothing; 5.0 → 5.1 adds 0.1 s; the point at x = -3 is outside.
    assert.ok(near(grid.seconds[9 * 20 + 15], 0.1), `cell (15,9): ${grid.seconds[9 * 20 + 15]}`);
    assert.ok(near(grid.total, 1.1), `total ${grid.total}`);
    assert.ok(near(grid.max, 1.0));
  });

  it('stays small and finite for nonsense rooms', () => {
    const grid = occupancy([], { width_m: 1e12, depth_m: NaN }, 0.1);
    assert.ok(grid.nx <= 2000 && grid.ny >= 1);
    assert.equal(grid.max, 0);
  });

  it('colour ramp is clamped', () => {
    assert.deepEqual(ramp(-1), ramp(0));
    assert.deepEqual(ramp(2), ramp(1));
  });
});

describe('camera', () => {
  it('puts room +y up on screen and round-trips points', () => {
    const cam = new Camera();
    cam.width = 800;
    cam.height = 600;
    cam.fit(0, 0, 6.8, 5.2, 40);
    const [, yLow] = cam.toScreen(1, 0);
    const [, yHigh] = cam.toScreen(1, 5);
    assert.ok(yHigh < yLow, 'larger room y is higher on screen');
    const [xLeft] = cam.toScreen(0, 1);
    const [xRight] = cam.toScreen(6, 1);
    assert.ok(xRight > xLeft);
    const [sx, sy] = cam.toScreen(3.3, 1.7);
    const [rx, ry] = cam.toRoom(sx, sy);
    assert.ok(near(rx, 3.3) && near(ry, 1.7));
    // The whole room fits within the margin.
    const [ax, ay] = cam.toScreen(0, 5.2);
    const [bx, by] = cam.toScreen(6.8, 0);
    assert.ok(ax >= 39.9 && ay >= 39.9 && bx <= 760.1 && by <= 560.1);
  });

  it('zooms about the cursor', () => {
    const cam = new Camera();
    cam.width = 800;
    cam.height = 600;
    cam.fit(0, 0, 10, 10);
    const before = cam.toRoom(200, 100);
    cam.zoomAt(200, 100, 3);
    const after = cam.toRoom(200, 100);
    assert.ok(near(before[0], after[0]) && near(before[1], after[1]));
    cam.zoomAt(200, 100, 1e12);
    assert.ok(Number.isFinite(cam.scale) && cam.scale <= 4000);
  });
});

describe('answers', () => {
  it('reads lists bare or wrapped', () => {
    assert.deepEqual(listOf([1], 'x'), [1]);
    assert.deepEqual(listOf({ x: [2] }, 'x'), [2]);
    assert.deepEqual(listOf(null, 'x'), []);
  });

  it('gives every sensor a sensor_id', () => {
    assert.deepEqual(normalizeSensors({ sensors: [{ sensor_id: 'a', pose: {} }] }).map((s) => s.sensor_id), ['a']);
    assert.deepEqual(normalizeSensors({ b: { pose: {} } }).map((s) => s.sensor_id), ['b']);
    assert.deepEqual(normalizeSensors([{ pose: {} }, null]).map((s) => s.sensor_id), ['sensor-0']);
  });
});

describe('zone editing', () => {
  const zone = { id: 7, version: 3, name: 'queue', kind: 'polygon', points: [[0, 0], [2, 0], [2, 1]], capacity: 4 };

  it('edits a copy of the zone and grabs the nearest vertex within the radius', () => {
    const draft = editDraft(zone);
    assert.equal(draft.id, 7);
    assert.equal(draft.version, 3);
    const cam = new Camera();
    cam.width = 800;
    cam.height = 600;
    cam.fit(0, 0, 4, 3, 0);
    const [sx, sy] = cam.toScreen(2, 0);
    assert.equal(vertexAt(draft, cam, sx + 3, sy - 3), 1);
    assert.equal(vertexAt(draft, cam, sx + 30, sy), -1);
    moveDraftPoint(draft, 1, 3.12345, -0.5);
    assert.deepEqual(draft.points[1], [3.123, -0.5]);
    assert.deepEqual(zone.points[1], [2, 0], 'the stored definition is untouched');
    moveDraftPoint(draft, 1, NaN, 0);
    moveDraftPoint(draft, 9, 1, 1);
    assert.deepEqual(draft.points[1], [3.123, -0.5]);
  });

  it('sends the fields given, so the server judges them; lines carry neither', () => {
    const draft = editDraft(zone);
    assert.deepEqual(draftBody(draft, 'q', 0, 30), { name: 'q', kind: 'polygon', points: draft.points, capacity: 0, loitering_s: 30 });
    assert.deepEqual(draftBody(draft, 'q', NaN, NaN), { name: 'q', kind: 'polygon', points: draft.points });
    const line = editDraft({ id: 1, version: 1, name: 'door', kind: 'line', points: [[0, 0], [1, 0]] });
    assert.deepEqual(draftBody(line, 'door', 3, 5), { name: 'door', kind: 'line', points: [[0, 0], [1, 0]] });
  });

  it('maps problem pointers to the form fields', () => {
    assert.equal(fieldOfPointer('/points'), 'points');
    assert.equal(fieldOfPointer('/points/2/0'), 'points');
    assert.equal(fieldOfPointer('/capacity'), 'capacity');
    assert.equal(fieldOfPointer('/loitering_s'), 'loitering_s');
    assert.equal(fieldOfPointer('/name'), 'name');
    assert.equal(fieldOfPointer(''), 'other');
    assert.equal(fieldOfPointer(undefined), 'other');
    assert.deepEqual(fieldErrors({ errors: [{ pointer: '/points', detail: 'crosses itself' }, { detail: 'no pointer' }, null] }), [
      { pointer: '/points', detail: 'crosses itself' },
    ]);
    assert.deepEqual(fieldErrors(null), []);
  });
});

describe('session occupancy series', () => {
  it('steps up and down with enter and exit, one step per frame, from t0 to t1', () => {
    const series = occupancySeries(
      [
        { type: 'enter', stamp: 11, zone_id: 1 },
        { type: 'enter', stamp: 11, zone_id: 1 },
        { type: 'crossing', stamp: 12, zone_id: 2 },
        { type: 'over_capacity', stamp: 11, zone_id: 1 },
        { type: 'exit', stamp: 13, zone_id: 1 },
        { type: 'enter', stamp: 14, zone_id: 3 },
        { type: 'exit', stamp: 'x', zone_id: 3 },
      ],
      10,
      20,
    );
    assert.deepEqual([...series.keys()], [1, 3]);
    assert.deepEqual(series.get(1), [[10, 0], [11, 2], [13, 1], [20, 1]]);
    assert.deepEqual(series.get(3), [[10, 0], [14, 1], [20, 1]]);
  });

  it('never counts below zero when early events were pruned', () => {
    const series = occupancySeries([{ type: 'exit', stamp: 5, zone_id: 1 }, { type: 'enter', stamp: 6, zone_id: 1 }], 0, 6);
    assert.deepEqual(series.get(1), [[0, 0], [5, 0], [6, 1]]);
  });
});
