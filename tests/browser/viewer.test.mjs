// End-to-end test of the viewer: the real `lidarspace demo` (server plus a
// simulated gateway streaming walkers through the public API), Debian's
// chromium driven by playwright-core, and the URL the demo prints.
//
//   cargo build -p lidarspace && (cd tests/browser && npm ci) && node --test tests/browser/
//
// LIDARSPACE_BIN overrides the binary (default target/debug/lidarspace);
// CHROMIUM overrides the browser (default /usr/bin/chromium).

import { after, before, describe, it } from 'node:test';
import assert from 'node:assert/strict';
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

const repoRoot = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '../..');
const serverBin = process.env.LIDARSPACE_BIN || path.join(repoRoot, 'target/debug/lidarspace');
const chromiumBin = process.env.CHROMIUM || '/usr/bin/chromium';
const screenshotDir = path.join(repoRoot, 'target');

/** How long the demo may take to print its URL, milliseconds. */
const STARTUP_TIMEOUT_MS = 60_000;

let server = null;
let serverLog = '';
let context = null;
let page = null;
let workDir = null;
let viewerUrl = null;
/** The live session while a zone was edited: its chart and events are checked once it is closed. */
let editedSession = null;
/** Console errors and uncaught page errors seen during the whole test. */
const consoleErrors = [];
/** Console errors a test provoked on purpose (the browser logs every refused request). */
const expectedConsoleErrors = [];

/** Starts the demo and resolves with the viewer URL it prints (the one with the token in the fragment). */
function startDemo() {
  return new Promise((resolve, reject) => {
    if (!fs.existsSync(serverBin)) {
      reject(new Error(`no server binary at ${serverBin}: run \`cargo build -p lidarspace\` or set LIDARSPACE_BIN`));
      return;
    }
    const db = path.join(workDir, 'demo.db');
    server = spawn(serverBin, ['demo', '--bind', '127.0.0.1:0', '--database', `sqlite://${db}`], {
      cwd: workDir,
      env: { ...process.env, RUST_LOG: process.env.RUST_LOG || 'info', NO_COLOR: '1' },
      stdio: ['ignore', 'pipe', 'pipe'],
    });
    const timer = setTimeout(() => reject(new Error(`the demo printed no viewer URL within ${STARTUP_TIMEOUT_MS} ms:\n${serverLog}`)), STARTUP_TIMEOUT_MS);
    const scan = (chunk) => {
      serverLog += chunk.toString();
      // The viewer URL carries the read token in the fragment.
      const match = serverLog.match(/https?:\/\/[^\s"'<>]+#[^\s"'<>]*token=[^\s"'<>]+/);
      if (match) {
        clearTimeout(timer);
        resolve(match[0]);
      }
    };
    server.stdout.on('data', scan);
    server.stderr.on('data', scan);
    server.on('error', (err) => {
      clearTimeout(timer);
      reject(err);
    });
    server.on('exit', (code, signal) => {
      clearTimeout(timer);
      reject(new Error(`the demo exited early (code ${code}, signal ${signal}):\n${serverLog}`));
    });
  });
}

async function stopDemo() {
  if (!server || server.exitCode !== null || server.signalCode !== null) return;
  const exited = new Promise((resolve) => server.once('exit', resolve));
  server.kill('SIGTERM');
  const timeout = new Promise((resolve) => setTimeout(() => resolve('timeout'), 10_000));
  if ((await Promise.race([exited, timeout])) === 'timeout') {
    server.kill('SIGKILL');
    await exited;
  }
}

/** The viewer's state, as the page exposes it. */
function viewerState() {
  return page.evaluate(() => JSON.parse(JSON.stringify(window.lidarspace)));
}

describe('lidarspace viewer against the real demo', () => {
  before(async () => {
    workDir = fs.mkdtempSync(path.join(os.tmpdir(), 'lidarspace-viewer-'));
    viewerUrl = await startDemo();
    const profile = path.join(workDir, 'chromium-profile');
    fs.mkdirSync(profile);
    context = await chromium.launchPersistentContext(profile, {
      executablePath: chromiumBin,
      headless: true,
      viewport: { width: 1280, height: 800 },
      args: [
        '--headless',
        '--no-sandbox',
        '--disable-gpu',
        '--disable-quic',
        '--no-first-run',
        '--disable-background-networking',
        '--disable-component-update',
        '--disable-sync',
      ],
    });
    page = context.pages()[0] || (await context.newPage());
    page.on('console', (msg) => {
      if (msg.type() === 'error') consoleErrors.push(`console: ${msg.text()} @ ${JSON.stringify(msg.location())}`);
    });
    page.on('pageerror', (err) => consoleErrors.push(`pageerror: ${err.message}`));
    await page.goto(viewerUrl);
  });

  after(async () => {
    try {
      if (page) {
        fs.mkdirSync(screenshotDir, { recursive: true });
        await page.screenshot({ path: path.join(screenshotDir, 'viewer-last.png') });
      }
    } finally {
      if (context) await context.close();
      await stopDemo();
      if (workDir) fs.rmSync(workDir, { recursive: true, force: true });
    }
  });

  it('keeps the token out of the address bar and in sessionStorage', async () => {
    const where = await page.evaluate(() => ({ hash: location.hash, stored: sessionStorage.getItem('lidarspace.token') }));
    const printed = new URL(viewerUrl).hash.match(/token=([^&]+)/)[1];
    assert.equal(where.stored, decodeURIComponent(printed));
    assert.ok(!where.hash.includes('token='), `token still in the URL: ${where.hash}`);
  });

  it('connects to the live stream and shows the room with its sensors', async () => {
    await page.waitForFunction(() => window.lidarspace.connected, null, { timeout: 20_000 });
    await page.waitForFunction(() => window.lidarspace.sensors.length > 0, null, { timeout: 10_000 });
    const s = await viewerState();
    assert.ok(s.room && s.room.width_m > 0 && s.room.depth_m > 0, `room: ${JSON.stringify(s.room)}`);
    assert.equal(await page.getAttribute('#status', 'data-status'), 'live');
    assert.ok(s.live_session, 'the live stream names its session');
  });

  it('shows live people whose positions change', async () => {
    await page.waitForFunction(() => window.lidarspace.people.length > 0, null, { timeout: 30_000 });
    const first = await viewerState();
    const framesBefore = first.frames_received;
    // Walkers move: some track seen in both samples must have moved by more than 5 cm.
    await page.waitForFunction(
      ([before]) => {
        const now = window.lidarspace.people;
        return now.some((p) => {
          const q = before.find((b) => b.track_id === p.track_id);
          return q && Math.hypot(p.x - q.x, p.y - q.y) > 0.05;
        });
      },
      [first.people],
      { timeout: 15_000 },
    );
    const later = await viewerState();
    assert.ok(later.frames_received > framesBefore, 'frames keep coming');
    for (const p of later.people) {
      assert.ok(Number.isFinite(p.x) && Number.isFinite(p.y), `person ${JSON.stringify(p)}`);
      assert.ok(p.x > -1 && p.x < later.room.width_m + 1 && p.y > -1 && p.y < later.room.depth_m + 1, `person outside the room: ${JSON.stringify(p)}`);
    }
    // Trails build up behind people.
    await page.waitForFunction(() => window.lidarspace.people.some((p) => p.trail > 3), null, { timeout: 10_000 });
    const drawn = Number(await page.getAttribute('#view', 'data-people'));
    assert.ok(drawn > 0, 'the canvas drew people');
    fs.mkdirSync(screenshotDir, { recursive: true });
    await page.screenshot({ path: path.join(screenshotDir, 'viewer.png') });
  });

  it('draws the line map', async () => {
    await page.waitForFunction(() => window.lidarspace.map_segments > 0, null, { timeout: 60_000 });
    const segments = Number(await page.getAttribute('#view', 'data-segments'));
    assert.ok(segments > 0);
    fs.mkdirSync(screenshotDir, { recursive: true });
    await page.screenshot({ path: path.join(screenshotDir, 'viewer.png') });
  });

  it('shows foreground points when asked, over a new stream', async () => {
    const before = await viewerState();
    assert.equal(before.points_received, 0, 'no points unless asked for');
    await page.check('#layer-points');
    await page.waitForFunction(() => window.lidarspace.connected && window.lidarspace.points_received > 0, null, { timeout: 20_000 });
    await page.screenshot({ path: path.join(screenshotDir, 'viewer-points.png') });
    await page.uncheck('#layer-points');
    await page.waitForFunction(() => window.lidarspace.connected, null, { timeout: 20_000 });
  });

  it('pans with a drag and zooms with the wheel', async () => {
    const box = await page.locator('#view').boundingBox();
    const cx = box.x + box.width / 2;
    const cy = box.y + box.height / 2;
    const before = (await viewerState()).camera;
    await page.mouse.move(cx, cy);
    await page.mouse.down();
    await page.mouse.move(cx + 100, cy + 50, { steps: 5 });
    await page.mouse.up();
    const panned = (await viewerState()).camera;
    // Dragging right moves the view left in x; dragging down moves it up in y (y goes up on screen).
    assert.ok(Math.abs(panned.cx - (before.cx - 100 / before.scale)) < 1e-6, `cx ${before.cx} → ${panned.cx}`);
    assert.ok(Math.abs(panned.cy - (before.cy + 50 / before.scale)) < 1e-6, `cy ${before.cy} → ${panned.cy}`);
    await page.mouse.wheel(0, -300);
    await page.waitForFunction((s) => window.lidarspace.camera.scale > s, before.scale, { timeout: 5_000 });
    await page.dblclick('#view');
    const fitted = (await viewerState()).camera;
    assert.ok(Math.abs(fitted.scale - before.scale) < 1e-6, 'double-click fits the room again');
  });

  it('lets an admin draw a zone on the map and shows its live count change', async () => {
    const admin = serverLog.match(/admin token: (\S+)/);
    assert.ok(admin, 'the demo prints its admin token');
    const before = await viewerState();
    assert.equal(before.mode, 'live');
    await page.fill('#admin-token', admin[1]);
    await page.click('#admin-use');
    await page.fill('#zone-name', 'left half');
    await page.fill('#zone-capacity', '2');
    await page.click('#draw-zone');
    const { width_m: w, depth_m: d } = before.room;
    const corners = [[0.05, 0.05], [w / 2, 0.05], [w / 2, d - 0.05], [0.05, d - 0.05]];
    for (const corner of corners) {
      const at = await page.evaluate(([x, y]) => window.lidarspace.pageOf(x, y), corner);
      await page.mouse.click(at.x, at.y);
    }
    assert.deepEqual((await viewerState()).drafting, { kind: 'polygon', points: 4 });
    await page.click('#finish-zone');
    await page.waitForFunction(() => window.lidarspace.zones.some((z) => z.name === 'left half'), null, { timeout: 10_000 });
    const drawn = await viewerState();
    assert.equal(drawn.drafting, null);
    const zone = drawn.zones.find((z) => z.name === 'left half');
    assert.equal(zone.kind, 'polygon');
    assert.equal(zone.points, 4);
    // The server stored the corners that were clicked (within a pixel).
    const stored = await page.evaluate(
      async ([room, id, token]) => (await (await fetch(`/api/v1/rooms/${room}/zones/${id}`, { headers: { Authorization: `Bearer ${token}` } })).json()).points,
      [before.room.id, zone.id, admin[1]],
    );
    const pixel = 1.5 / drawn.camera.scale;
    stored.forEach(([x, y], i) => assert.ok(Math.hypot(x - corners[i][0], y - corners[i][1]) < pixel, `corner ${i}: ${x}, ${y}`));
    // Live counts: walkers cross its border, so its entries and exits grow.
    const movesAbove = ([id, n]) => {
      const z = window.lidarspace.zones.find((q) => q.id === id);
      return z !== undefined && z.entries + z.exits > n;
    };
    await page.waitForFunction(movesAbove, [zone.id, 0], { timeout: 30_000 });
    const first = (await viewerState()).zones.find((z) => z.id === zone.id);
    await page.waitForFunction(movesAbove, [zone.id, first.entries + first.exits], { timeout: 60_000 });
    const listed = await page.textContent(`#zones-list li[data-zone-id="${zone.id}"]`);
    assert.match(listed, /left half · \d+\/2 inside/);
    assert.ok((await viewerState()).zone_events > 0, 'zone events are listed');
    await page.screenshot({ path: path.join(screenshotDir, 'viewer-zones.png') });
  });

  it('lets an admin edit a zone: a self-crossing shape shows the pointer, a good one is a new version the count follows', async () => {
    const admin = serverLog.match(/admin token: (\S+)/)[1];
    const before = await viewerState();
    const { width_m: w, depth_m: d } = before.room;
    const zone = before.zones.find((z) => z.name === 'left half');
    assert.equal(zone.version, 1);
    const stored = () =>
      page.evaluate(
        async ([room, id, token]) => (await fetch(`/api/v1/rooms/${room}/zones/${id}`, { headers: { Authorization: `Bearer ${token}` } })).json(),
        [before.room.id, zone.id, admin],
      );
    /** Drags the draft's vertex at room point `from` to room point `to`. */
    const dragVertex = async (from, to) => {
      const a = await page.evaluate(([x, y]) => window.lidarspace.pageOf(x, y), from);
      const b = await page.evaluate(([x, y]) => window.lidarspace.pageOf(x, y), to);
      await page.mouse.move(a.x, a.y);
      await page.mouse.down();
      await page.mouse.move(b.x, b.y, { steps: 4 });
      await page.mouse.up();
    };
    const edit = `#zones-list li[data-zone-id="${zone.id}"] .zone-edit`;

    // Corner 0 dragged across the far edge: the polygon crosses itself, the server refuses it.
    await page.click(edit);
    assert.deepEqual((await viewerState()).drafting, { kind: 'polygon', points: 4, id: zone.id });
    assert.equal(await page.inputValue('#zone-name'), 'left half');
    assert.equal(await page.inputValue('#zone-capacity'), '2');
    await dragVertex([0.05, 0.05], [w / 2 + 0.5, d / 2]);
    expectedConsoleErrors.push(new RegExp(`status of 422 .*/api/v1/rooms/${before.room.id}/zones/${zone.id}"`));
    await page.click('#finish-zone');
    await page.waitForFunction(() => window.lidarspace.zone_errors.length > 0, null, { timeout: 10_000 });
    const refused = (await viewerState()).zone_errors;
    assert.ok(refused.some((e) => e.pointer === '/points' && /intersects itself/.test(e.detail)), JSON.stringify(refused));
    assert.match(await page.textContent('#zone-error-points'), /^\/points: the polygon intersects itself/);
    assert.equal((await viewerState()).drafting.id, zone.id, 'the refused draft stays for fixing');
    assert.equal((await stored()).version, 1, 'nothing stored');
    await page.click('#cancel-zone');
    assert.equal((await viewerState()).drafting, null);
    assert.equal(await page.textContent('#zone-error-points'), '');

    // The right-hand corners dragged to the far wall: the zone covers the room.
    await page.click(edit);
    await dragVertex([w / 2, 0.05], [w - 0.05, 0.05]);
    await dragVertex([w / 2, d - 0.05], [w - 0.05, d - 0.05]);
    await page.fill('#zone-name', 'whole room');
    await page.fill('#zone-loitering', '60');
    await page.click('#finish-zone');
    await page.waitForFunction((id) => window.lidarspace.zones.some((z) => z.id === id && z.version === 2), zone.id, { timeout: 10_000 });
    const now = await stored();
    assert.equal(now.version, 2);
    assert.equal(now.name, 'whole room');
    assert.equal(now.capacity, 2);
    assert.equal(now.loitering_s, 60);
    const pixel = 1.5 / before.camera.scale;
    const expected = [[0.05, 0.05], [w - 0.05, 0.05], [w - 0.05, d - 0.05], [0.05, d - 0.05]];
    now.points.forEach(([x, y], i) => assert.ok(Math.hypot(x - expected[i][0], y - expected[i][1]) < pixel, `corner ${i}: ${x}, ${y}`));
    assert.equal((await viewerState()).drafting, null);
    // The count follows the new border: everyone in the room is inside, also those right of the old one.
    await page.waitForFunction(
      ([id, w, d]) => {
        const s = window.lidarspace;
        const z = s.zones.find((q) => q.id === id);
        const inside = s.people.filter((p) => p.x > 0.2 && p.x < w - 0.2 && p.y > 0.2 && p.y < d - 0.2);
        return z && s.people.length > 0 && inside.length === s.people.length && z.occupancy === s.people.length && s.people.some((p) => p.x > w / 2 + 0.2);
      },
      [zone.id, w, d],
      { timeout: 20_000 },
    );
    assert.match(await page.textContent(`#zones-list li[data-zone-id="${zone.id}"]`), /whole room · \d+\/2 inside/);
    editedSession = (await viewerState()).live_session;
    await page.screenshot({ path: path.join(screenshotDir, 'viewer-zone-edit.png') });
  });

  it('plays back a closed session with its tracks', async () => {
    // The demo closes sessions as it goes; wait until the picker lists a closed one.
    await page.waitForFunction(() => window.lidarspace.sessions.some((s) => s.state === 'closed'), null, { timeout: 90_000 });
    const { sessions } = await viewerState();
    const opened = sessions.map((s) => Date.parse(s.opened_at));
    for (let i = 1; i < opened.length; i++) assert.ok(opened[i - 1] >= opened[i], 'sessions newest first');
    const closed = sessions.find((s) => s.state === 'closed');
    await page.selectOption('#session-select', String(closed.id));
    await page.waitForFunction(
      (id) => window.lidarspace.mode === 'playback' && window.lidarspace.session === id && !window.lidarspace.playback.loading,
      String(closed.id),
      { timeout: 30_000 },
    );
    const loaded = (await viewerState()).playback;
    assert.ok(loaded.tracks > 0, `session ${closed.id} has tracks`);
    assert.ok(loaded.t1 > loaded.t0, 'the session spans some time');
    await page.selectOption('#speed', '8');
    await page.click('#play');
    await page.waitForFunction(() => window.lidarspace.playback.playing, null, { timeout: 5_000 });
    await page.waitForFunction(
      (t0) => window.lidarspace.playback.t > t0 + 1 && window.lidarspace.people.length > 0,
      loaded.t0,
      { timeout: 30_000 },
    );
    const playing = await viewerState();
    assert.equal(playing.mode, 'playback');
    assert.ok(playing.map_segments >= 0);
    // The scrubber follows playback time.
    const scrub = Number(await page.inputValue('#scrubber'));
    assert.ok(scrub > 0, `scrubber at ${scrub}`);
    await page.screenshot({ path: path.join(screenshotDir, 'viewer-playback.png') });

    // Pause, then seek with the scrubber.
    await page.click('#play');
    await page.waitForFunction(() => !window.lidarspace.playback.playing, null, { timeout: 5_000 });
    await page.locator('#scrubber').evaluate((el) => {
      el.value = el.max;
      el.dispatchEvent(new Event('input', { bubbles: true }));
    });
    const end = (await viewerState()).playback;
    assert.ok(Math.abs(end.t - end.t1) < 0.02, `seeked to the end: ${end.t} vs ${end.t1}`);
  });

  it('draws the occupancy heatmap of the session', async () => {
    await page.check('#layer-heatmap');
    await page.waitForFunction(() => window.lidarspace.heatmap && window.lidarspace.heatmap.occupied_cells > 0, null, { timeout: 30_000 });
    const h = (await viewerState()).heatmap;
    assert.equal(h.cell_m, 0.1);
    assert.ok(h.total_s > 0 && h.max_s > 0 && h.max_s <= h.total_s);
    await page.screenshot({ path: path.join(screenshotDir, 'viewer-heatmap.png') });
    await page.uncheck('#layer-heatmap');
  });

  it('goes back to live', async () => {
    await page.selectOption('#session-select', '');
    await page.waitForFunction(() => window.lidarspace.mode === 'live' && window.lidarspace.people.length > 0, null, { timeout: 20_000 });
  });

  it('shows a recorded session\'s occupancy chart and its events, as the API has them', async () => {
    const admin = serverLog.match(/admin token: (\S+)/)[1];
    const start = await viewerState();
    const sessionId = editedSession;
    assert.ok(sessionId, 'a zone was edited in a live session');
    const zone = start.zones.find((z) => z.name === 'whole room');
    // The session the zone was edited in closes within the demo's 27 s cycle (the playback test waited for it).
    await page.waitForFunction((id) => window.lidarspace.sessions.some((s) => s.id === id && s.state === 'closed'), sessionId, { timeout: 60_000 });
    await page.selectOption('#session-select', sessionId);
    await page.waitForFunction(
      (id) => {
        const s = window.lidarspace;
        return s.session === id && s.session_chart && !s.session_chart.loading && s.session_events && !s.session_events.loading;
      },
      sessionId,
      { timeout: 30_000 },
    );
    const api = (url) =>
      page.evaluate(async ([url, token]) => (await fetch(url, { headers: { Authorization: `Bearer ${token}` } })).json(), [url, admin]);
    const apiIds = async (query) => {
      const ids = [];
      let cursor = null;
      do {
        const page = await api(`/api/v1/sessions/${sessionId}/events?limit=1000${query}${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ''}`);
        ids.push(...page.events.map((e) => e.id));
        cursor = page.next_cursor;
      } while (cursor);
      return ids;
    };
    /** Clicks More until the table has every page, and returns its ids (the state's and the rows'). */
    const tableIds = async () => {
      while (!(await page.isDisabled('#events-more'))) {
        const n = (await viewerState()).session_events.ids.length;
        await page.click('#events-more');
        await page.waitForFunction((n) => !window.lidarspace.session_events.loading && window.lidarspace.session_events.ids.length > n, n, { timeout: 10_000 });
      }
      const rows = await page.$$eval('#session-events tr', (trs) => trs.map((tr) => tr.dataset.eventId));
      const { ids } = (await viewerState()).session_events;
      assert.deepEqual(rows, ids);
      return ids;
    };

    // The chart: the zone's line from its enter/exit events, and its per-minute stats over the session.
    const chart = (await viewerState()).session_chart;
    assert.ok(chart.complete);
    assert.ok(chart.points > 0 && Number(await page.getAttribute('#occupancy-chart', 'data-points')) === chart.points);
    const charted = chart.zones.find((z) => z.zone_id === zone.id);
    assert.ok(charted, `zone ${zone.id} charted: ${JSON.stringify(chart.zones)}`);
    const movesIds = await apiIds(`&zone=${zone.id}&type=enter,exit`);
    assert.ok(movesIds.length > 0, 'people entered and left the zone');
    assert.ok(charted.steps > 2, `steps: ${charted.steps}`);
    const stats = await api(`/api/v1/rooms/${start.room.id}/zones/${zone.id}/stats?bucket=1m&from=${chart.t0}&to=${chart.t1}`);
    assert.ok(stats.buckets.length > 0);
    assert.equal(charted.buckets, stats.buckets.length);

    // The table lists every event the API has for the session, in its order; filters are the API's.
    const all = await tableIds();
    assert.ok(all.length > 0);
    assert.deepEqual(all, await apiIds(''));
    await page.selectOption('#events-type', 'enter');
    await page.waitForFunction(() => window.lidarspace.session_events.type === 'enter' && !window.lidarspace.session_events.loading, null, { timeout: 10_000 });
    const enters = await tableIds();
    assert.deepEqual(enters, await apiIds('&type=enter'));
    assert.ok(enters.length > 0 && enters.length < all.length);
    await page.selectOption('#events-type', '');
    await page.selectOption('#events-zone', String(zone.id));
    await page.waitForFunction((id) => window.lidarspace.session_events.zone === String(id) && !window.lidarspace.session_events.loading, zone.id, { timeout: 10_000 });
    assert.deepEqual(await tableIds(), await apiIds(`&zone=${zone.id}`));
    await page.screenshot({ path: path.join(screenshotDir, 'viewer-session-zones.png') });
    await page.selectOption('#session-select', '');
    await page.waitForFunction(() => window.lidarspace.mode === 'live', null, { timeout: 10_000 });
  });

  it('lets an admin draw a counting line, move its end and delete it', async () => {
    const { room } = await viewerState();
    const { width_m: w, depth_m: d } = room;
    await page.fill('#zone-name', 'door');
    await page.click('#draw-line');
    for (const end of [[w / 2, 0.5], [w / 2, d - 0.5]]) {
      const at = await page.evaluate(([x, y]) => window.lidarspace.pageOf(x, y), end);
      await page.mouse.click(at.x, at.y);
    }
    await page.waitForFunction(() => window.lidarspace.zones.some((z) => z.name === 'door'), null, { timeout: 10_000 });
    const line = (await viewerState()).zones.find((z) => z.name === 'door');
    assert.deepEqual([line.kind, line.points, line.version], ['line', 2, 1]);
    await page.click(`#zones-list li[data-zone-id="${line.id}"] .zone-edit`);
    const a = await page.evaluate(([x, y]) => window.lidarspace.pageOf(x, y), [w / 2, d - 0.5]);
    const b = await page.evaluate(([x, y]) => window.lidarspace.pageOf(x, y), [w / 2 + 1, d - 0.5]);
    await page.mouse.move(a.x, a.y);
    await page.mouse.down();
    await page.mouse.move(b.x, b.y, { steps: 4 });
    await page.mouse.up();
    await page.click('#finish-zone');
    await page.waitForFunction((id) => window.lidarspace.zones.some((z) => z.id === id && z.version === 2), line.id, { timeout: 10_000 });
    const admin = serverLog.match(/admin token: (\S+)/)[1];
    const stored = await page.evaluate(
      async ([room, id, token]) => (await (await fetch(`/api/v1/rooms/${room}/zones/${id}`, { headers: { Authorization: `Bearer ${token}` } })).json()).points,
      [room.id, line.id, admin],
    );
    const pixel = 1.5 / (await viewerState()).camera.scale;
    assert.ok(Math.hypot(stored[1][0] - (w / 2 + 1), stored[1][1] - (d - 0.5)) < pixel, `moved end: ${stored[1]}`);
    assert.ok(Math.hypot(stored[0][0] - w / 2, stored[0][1] - 0.5) < pixel, `kept end: ${stored[0]}`);
    await page.click(`#zones-list li[data-zone-id="${line.id}"] .zone-delete`);
    await page.waitForFunction((id) => !window.lidarspace.zones.some((z) => z.id === id), line.id, { timeout: 10_000 });
  });

  it('connects with a token pasted into the field', async () => {
    // A new tab has its own sessionStorage: no token until one is pasted.
    const tab = await context.newPage();
    tab.on('console', (msg) => {
      if (msg.type() === 'error') consoleErrors.push(`tab console: ${msg.text()}`);
    });
    tab.on('pageerror', (err) => consoleErrors.push(`tab pageerror: ${err.message}`));
    const url = new URL(viewerUrl);
    await tab.goto(`${url.origin}/`);
    await tab.waitForFunction(() => window.lidarspace && window.lidarspace.status === 'error', null, { timeout: 10_000 });
    assert.match((await tab.evaluate(() => window.lidarspace.errors)).join('\n'), /no read token/);
    const token = decodeURIComponent(url.hash.match(/token=([^&]+)/)[1]);
    await tab.fill('#token', token);
    await tab.click('#connect');
    await tab.waitForFunction(() => window.lidarspace.connected && window.lidarspace.people.length > 0, null, { timeout: 20_000 });
    const s = await tab.evaluate(() => ({ errors: window.lidarspace.errors, room: window.lidarspace.room }));
    assert.deepEqual(s.errors, [], 'connecting clears the earlier error');
    assert.ok(s.room && s.room.id, 'the only room the token reads is picked');
    await tab.close();
  });

  it('logged no console errors and no viewer errors', async () => {
    const s = await viewerState();
    assert.deepEqual(s.errors, []);
    assert.deepEqual(consoleErrors.filter((e) => !expectedConsoleErrors.some((re) => re.test(e))), []);
  });
});
