// The incident commander's dashboard (issue 13) in a real browser (Debian's Chromium through
// playwright-core; never a download): alerts, posture, site plans, floors and zones.
//
// Environment:
//   BASE_URL        the service, e.g. http://127.0.0.1:8080
//   TOKEN           an admin token
//   OPERATOR_TOKEN  an operator token labelled OPERATOR_LABEL (default "Cmdr Vega")
//   SUBJECT_ID      a subject whose gateway streams now (walking) and falls once READY_FILE exists
//   SITE_ID         a site with at least 2 floors, the subject's height on one of them, a plan
//   READY_FILE      written once the page shows the subject live and upright (the harness then
//                   makes it fall); unset: nothing is written and the fall is waited for (up to
//                   90 s, e.g. `posetrack demo --fall-every 1`)
//   SHOT_DIR        where the screenshots go (default: the current directory)
//   CHROMIUM        the browser (default /usr/bin/chromium)
//
// Checks, stopping at the first failure (exit code 1, a message on stderr):
//   a. signed in as the operator, the live view with SITE_ID chosen draws its plan; the floor
//      selector lists "All floors" and the site's floors; on the subject's floor its marker is
//      shown, on another floor faded (window.posetrack.drawnSubjects)
//   b. before the fall: the posture badge says walking or standing, the side view's trunk is
//      near vertical
//   c. READY_FILE written; the fall alert appears in the panel less than 1 s after its
//      started_at (a MutationObserver in the page times it); the lying alert follows; the
//      badge says lying and a trunk line is near horizontal; the beep counter went up; the
//      marker has the alarm ring
//   d. Acknowledge on the fall alert: the item says "Acknowledged by OPERATOR_LABEL", and so
//      does GET /alerts/{id}                                    alerts.png, posture.png, plan.png
//   e. as the admin: a zone drawn with 4 clicks on the map, named and saved, is in
//      GET /sites/SITE_ID with 4 vertices on the chosen floor; deleted from the list, it is gone
//   f. the history page marks the fall on the replay timeline (and the map)   history-alerts.png
//   g. no request of the page leaves BASE_URL's origin, and the page threw nothing
// and prints one JSON line {"ok": true, "alert_latency_ms": ..., ...}.

import { Failure, env, fail, launchChromium } from './common.mjs';
import fs from 'node:fs';
import path from 'node:path';

const WAIT_MS = 15000;
const LATENCY_LIMIT_MS = 1000;
const UPRIGHT = ['walking', 'standing'];

async function apiCall(base, token, route, init = {}) {
  const res = await fetch(`${base}/api/v1${route}`, {
    ...init,
    headers: { Authorization: `Bearer ${token}`, ...(init.headers || {}) },
  });
  const text = await res.text();
  let body = text;
  try {
    body = JSON.parse(text);
  } catch {
    // not JSON
  }
  return { status: res.status, body };
}

/** Waits for `fn(arg)` in the page to be truthy; fails with `what` on timeout. */
async function waitFor(page, what, fn, arg, timeout = WAIT_MS) {
  try {
    return await (await page.waitForFunction(fn, arg, { timeout, polling: 100 })).jsonValue();
  } catch (err) {
    if (err && err.name === 'TimeoutError') fail(`${what} (waited ${timeout / 1000} s)`);
    throw err;
  }
}

async function signIn(page, base, token) {
  await page.goto(`${base}/#/live`);
  await page.fill('#token-input', token);
  await page.click('#signin-button');
  await waitFor(page, 'signing in did not show the dashboard', () => {
    const app = document.getElementById('app');
    return app && !app.hidden && document.getElementById('signin').hidden;
  });
  if (!page.url().includes('#/live')) await page.evaluate(() => (location.hash = '#/live'));
  await waitFor(page, 'the live view (#view-live) is not shown', () => {
    const v = document.getElementById('view-live');
    return v && !v.hidden;
  });
}

/** Chooses the site (and waits for its plan to be drawn) and a floor ('all' or an index). */
async function chooseSite(page, siteId, floor) {
  await waitFor(
    page,
    `#live-site has no option for site ${siteId}`,
    (id) => !!document.querySelector(`#live-site option[value="${id}"]`),
    siteId,
  );
  await page.selectOption('#live-site', siteId);
  await page.selectOption('#live-floor', String(floor));
  await waitFor(
    page,
    'the site plan is not drawn on the live map (canvas#floor data-plan is not "drawn")',
    () => document.getElementById('floor').dataset.plan === 'drawn',
  );
}

/** The drawn marker of the subject (window.posetrack.drawnSubjects). */
function drawnSubject(page, subjectId) {
  return page.evaluate((id) => {
    const d = (window.posetrack.drawnSubjects || []).find((s) => s.id === Number(id));
    return d || null;
  }, subjectId);
}

/** A trunk line of the stick figure: {dx, dy, len} in SVG pixels (y down). */
function trunk(page, view) {
  return page.evaluate((v) => {
    const l = document.getElementById(`figure-${v}-trunk`);
    if (!l) return null;
    const n = (a) => Number(l.getAttribute(a));
    const dx = n('x2') - n('x1');
    const dy = n('y2') - n('y1');
    return { dx, dy, len: Math.hypot(dx, dy), posture: l.ownerSVGElement.getAttribute('data-posture') };
  }, view);
}

async function floors(page, base, token, subjectId, siteId) {
  const site = await apiCall(base, token, `/sites/${siteId}`);
  if (site.status !== 200) fail(`GET /sites/${siteId}: HTTP ${site.status} ${JSON.stringify(site.body)}`);
  if (!site.body.plan) fail(`site ${siteId} has no plan`);
  if (site.body.floors.length < 2) fail(`site ${siteId} needs 2 floors, has ${site.body.floors.length}`);
  const options = await page.$$eval('#live-floor option', (os) => os.map((o) => o.textContent.trim()));
  const want = ['All floors', ...site.body.floors.map((f) => f.name)];
  if (JSON.stringify(options) !== JSON.stringify(want)) {
    fail(`the floor selector lists ${JSON.stringify(options)}, not ${JSON.stringify(want)}`);
  }
  await waitFor(
    page,
    `subject ${subjectId} is not drawn on the live map (window.posetrack.drawnSubjects)`,
    (id) => (window.posetrack.drawnSubjects || []).some((s) => s.id === Number(id)),
    subjectId,
  );
  const z = (await drawnSubject(page, subjectId)).z;
  const on = site.body.floors.findIndex((f) => z >= f.base_m && z < f.base_m + f.height_m);
  if (on < 0) fail(`subject ${subjectId} is at z ${z}, on none of the site's floors`);
  const other = on === 0 ? 1 : 0;
  const seen = {};
  for (const [floor, shown] of [
    [on, true],
    [other, false],
    [on, true],
  ]) {
    await page.selectOption('#live-floor', String(floor));
    const d = await waitFor(
      page,
      `with floor "${site.body.floors[floor].name}" chosen, subject ${subjectId} is not ${shown ? 'shown' : 'faded'}`,
      ([id, want]) => {
        const s = (window.posetrack.drawnSubjects || []).find((x) => x.id === Number(id));
        return s && s.onFloor === want && (want ? s.alpha >= 0.5 : s.alpha < 0.5) ? s : null;
      },
      [subjectId, shown],
      5000,
    );
    seen[site.body.floors[floor].name] = { onFloor: d.onFloor, alpha: d.alpha };
  }
  return { site: site.body, floor: on, floors: seen, options };
}

/** The MutationObserver that times the alert items' arrival in the page. */
async function watchAlerts(page) {
  await page.evaluate(() => {
    const list = document.getElementById('alert-list');
    window.__alertSeen = [];
    const before = new Set([...list.querySelectorAll('li.alert')].map((li) => li.dataset.alertId));
    const obs = new MutationObserver((records) => {
      const now = performance.timeOrigin + performance.now();
      for (const r of records) {
        for (const n of r.addedNodes) {
          if (!(n instanceof HTMLElement) || !n.matches('li.alert')) continue;
          if (before.has(n.dataset.alertId) || window.__alertSeen.some((s) => s.id === n.dataset.alertId)) continue;
          window.__alertSeen.push({ id: n.dataset.alertId, kind: n.dataset.kind, startedAt: Number(n.dataset.startedAt), seenAt: now });
        }
      }
    });
    obs.observe(list, { childList: true });
  });
}

function newAlert(page, kind, timeout) {
  return waitFor(
    page,
    `no new "${kind}" alert appeared in the alert panel (#alert-list)`,
    (k) => (window.__alertSeen || []).find((s) => s.kind === k) || null,
    kind,
    timeout,
  );
}

async function fallAndLying(page, subjectId, readyFile) {
  await watchAlerts(page);
  const beeps0 = await page.evaluate(() => window.posetrack.alertBeeps || 0);
  if (readyFile) fs.writeFileSync(readyFile, `${Date.now()}\n`);
  const fall = await newAlert(page, 'fall', readyFile ? 30000 : 90000);
  const latency = fall.seenAt - fall.startedAt;
  if (!(latency < LATENCY_LIMIT_MS)) {
    fail(`the fall alert appeared ${Math.round(latency)} ms after its started_at (limit ${LATENCY_LIMIT_MS} ms)`);
  }
  const lying = await newAlert(page, 'lying', 20000);
  const posture = await waitFor(
    page,
    'the posture badge (#detail-posture) does not say lying after the fall',
    () => {
      const b = document.getElementById('detail-posture');
      return b && !b.hidden && b.dataset.level === 'lying' ? { text: b.textContent, posture: b.dataset.posture } : null;
    },
  );
  const side = await trunk(page, 'side');
  const front = await trunk(page, 'front');
  const flat = (t) => t && t.len > 15 && Math.abs(t.dy) < 0.35 * t.len;
  if (!flat(side) && !flat(front)) {
    fail(`lying, neither trunk line is near horizontal: side ${JSON.stringify(side)}, front ${JSON.stringify(front)}`);
  }
  const beeps = await waitFor(
    page,
    `the alarm beep counter (window.posetrack.alertBeeps) did not go up from ${beeps0}`,
    (b0) => (window.posetrack.alertBeeps > b0 ? window.posetrack.alertBeeps : null),
    beeps0,
    5000,
  );
  const marker = await waitFor(
    page,
    `subject ${subjectId}'s marker has no alarm ring during the fall alarm`,
    (id) => (window.posetrack.drawnSubjects || []).find((s) => s.id === Number(id) && s.alarm) || null,
    subjectId,
    5000,
  );
  return { fall, lying, latency, posture, side, front, beeps: beeps - beeps0, marker };
}

async function acknowledge(page, base, token, fall, label) {
  const sel = `#alert-list li.alert[data-alert-id="${fall.id}"]`;
  await page.click(`${sel} .ack-button`);
  const shown = await waitFor(
    page,
    `the fall alert does not say "Acknowledged by ${label}" after Acknowledge`,
    ([s, l]) => {
      const li = document.querySelector(s);
      const t = li ? li.querySelector('.alert-ack').textContent : '';
      return t.includes(`Acknowledged by ${l}`) ? t : null;
    },
    [sel, label],
  );
  const a = await apiCall(base, token, `/alerts/${fall.id}`);
  if (a.status !== 200 || !a.body.acknowledgement || a.body.acknowledgement.label !== label) {
    fail(`GET /alerts/${fall.id} after the acknowledgement: HTTP ${a.status} ${JSON.stringify(a.body)}`);
  }
  return shown;
}

async function screenshots(page, shot) {
  await page.screenshot({ path: shot('alerts.png') });
  await page.locator('#subject-detail').screenshot({ path: shot('posture.png') });
  await page.locator('#view-live .floor-wrap').screenshot({ path: shot('plan.png') });
}

/** e. As the admin: draw a zone with 4 clicks, save, check, delete. */
async function drawZone(browser, base, token, siteId, floor) {
  const context = await browser.newContext({ viewport: { width: 1280, height: 800 } });
  const page = await context.newPage();
  const errors = [];
  page.on('pageerror', (e) => errors.push(e.message));
  await signIn(page, base, token);
  await chooseSite(page, siteId, floor);
  await waitFor(page, 'the admin sees no zone tools (#zone-tools)', () => {
    const t = document.getElementById('zone-tools');
    return t && !t.hidden && !document.getElementById('zone-draw').disabled;
  });
  await page.click('#zone-draw');
  const box = await page.locator('#floor').boundingBox();
  const cx = box.x + box.width * 0.62;
  const cy = box.y + box.height * 0.45;
  const corners = [
    [-70, -50],
    [70, -50],
    [70, 50],
    [-70, 50],
  ];
  for (const [dx, dy] of corners) {
    await page.mouse.click(cx + dx, cy + dy);
    await page.waitForTimeout(120);
  }
  const drafting = await page.evaluate(() => window.posetrack.zones.drafting);
  if (drafting !== 4) fail(`after 4 clicks on the map the zone being drawn has ${drafting} corners`);
  await page.click('#zone-finish');
  const name = `Test zone ${Date.now() % 100000}`;
  await page.fill('#zone-name', name);
  await page.click('#zone-save');
  const sel = `#zone-list li[data-zone-name="${name}"]`;
  await page.waitForSelector(sel, { timeout: WAIT_MS }).catch(() => fail(`the saved zone "${name}" is not listed`));
  let site = await apiCall(base, token, `/sites/${siteId}`);
  const zone = (site.body.zones || []).find((z) => z.name === name);
  if (!zone) fail(`GET /sites/${siteId} has no zone "${name}" after saving it: ${JSON.stringify(site.body.zones)}`);
  if (zone.polygon.length !== 4 || zone.floor !== floor) {
    fail(`the zone saved has ${zone.polygon.length} vertices on floor ${zone.floor}, not 4 on floor ${floor}`);
  }
  await page.click(`${sel} .zone-delete`);
  await page.click(`${sel} .zone-delete`);
  await page.waitForSelector(sel, { state: 'detached', timeout: WAIT_MS }).catch(() => fail(`the deleted zone "${name}" is still listed`));
  site = await apiCall(base, token, `/sites/${siteId}`);
  if ((site.body.zones || []).some((z) => z.id === zone.id)) fail(`zone ${zone.id} is still in GET /sites/${siteId} after deleting it`);
  if (errors.length) fail(`the admin's page threw: ${errors.join(' | ')}`);
  await context.close();
  return { id: zone.id, name, polygon: zone.polygon, floor: zone.floor };
}

/** f. The history page marks the fall on the timeline. */
async function historyMarks(page, subjectId, fallId, shot) {
  await page.evaluate(() => (location.hash = '#/history'));
  await waitFor(page, 'the history page (#view-history) is not shown', () => {
    const v = document.getElementById('view-history');
    return v && !v.hidden && document.querySelectorAll('#history-subject option').length > 0;
  });
  if ((await page.inputValue('#history-subject')) !== String(subjectId)) {
    await page.selectOption('#history-subject', String(subjectId)); // loads it
  }
  // The load (and its alerts) settled: the button enabled, the same marks twice.
  await waitFor(page, 'the history page did not finish loading', () => !document.getElementById('history-load').disabled);
  await page.waitForTimeout(1000);
  const marks = await waitFor(
    page,
    `the history timeline has no mark of the fall alert ${fallId} (#replay-alerts)`,
    (id) => {
      const m = document.querySelector(`#replay-alerts .alert-mark[data-alert-id="${id}"]`);
      const h = window.posetrack.history;
      if (!m || !h || !h.alerts) return null;
      return { marks: document.querySelectorAll('#replay-alerts .alert-mark').length, alerts: h.alerts };
    },
    String(fallId),
    20000,
  );
  const fall = marks.alerts.find((a) => a.id === Number(fallId));
  if (!fall || fall.kind !== 'fall' || fall.replayT === null) fail(`the history probe places the fall at ${JSON.stringify(fall)}`);
  // Replay from the fall's mark (by keyboard: another stream's alert at the same time may lie
  // over it).
  await page.focus(`#replay-alerts .alert-mark[data-alert-id="${fallId}"]`);
  await page.keyboard.press('Enter');
  await waitFor(
    page,
    'clicking the fall mark did not move the replay to it',
    (t) => window.posetrack.history && Math.abs(window.posetrack.history.replayT - t) < 0.01,
    fall.replayT,
    5000,
  );
  await page.screenshot({ path: shot('history-alerts.png') });
  return { marks: marks.marks, fall_replay_t: fall.replayT };
}

async function main(state) {
  const base = env('BASE_URL').replace(/\/+$/, '');
  const token = env('TOKEN');
  const operatorToken = env('OPERATOR_TOKEN');
  const label = env('OPERATOR_LABEL', 'Cmdr Vega');
  const subjectId = String(Number(env('SUBJECT_ID')));
  const siteId = String(Number(env('SITE_ID')));
  const readyFile = env('READY_FILE', '');
  const shotDir = env('SHOT_DIR', '.');
  fs.mkdirSync(shotDir, { recursive: true });
  state.shotDir = shotDir;
  const shot = (name) => path.join(shotDir, name);
  const browser = await launchChromium();
  state.browser = browser;
  const context = await browser.newContext({ viewport: { width: 1280, height: 800 } });

  // g. The network log.
  const origin = new URL(base).origin;
  const wsOrigin = origin.replace(/^http/, 'ws');
  const foreign = [];
  const note = (kind, url, allowed) => {
    if (url.startsWith('data:') || url.startsWith('blob:')) return;
    let o = null;
    try {
      o = new URL(url).origin;
    } catch {
      // unparsable: foreign
    }
    if (!allowed.includes(o)) foreign.push(`${kind} ${url}`);
  };
  context.on('request', (r) => note('request', r.url(), [origin]));
  const page = await context.newPage();
  state.page = page;
  page.on('websocket', (ws) => note('websocket', ws.url(), [wsOrigin, origin]));
  const pageErrors = [];
  page.on('pageerror', (e) => pageErrors.push(e.message));

  // a. The operator, the site, its plan and floors.
  await signIn(page, base, operatorToken);
  await chooseSite(page, siteId, 'all');
  const floorFacts = await floors(page, base, token, subjectId, siteId);

  // b. Upright before the fall; following the subject puts it in the detail panel.
  const followed = await page.evaluate((id) => document.getElementById('subject-detail').dataset.subjectId === id, subjectId);
  if (!followed) await page.click(`#subject-list li[data-subject-id="${subjectId}"]`);
  const upright = await waitFor(
    page,
    `the posture badge (#detail-posture) does not say ${UPRIGHT.join(' or ')} before the fall`,
    ([id, ok]) => {
      const box = document.getElementById('subject-detail');
      const b = document.getElementById('detail-posture');
      if (!box || box.hidden || box.dataset.subjectId !== id || b.hidden) return null;
      return ok.includes(b.dataset.posture) ? { text: b.textContent, posture: b.dataset.posture } : null;
    },
    [subjectId, UPRIGHT],
    readyFile ? WAIT_MS : 90000,
  );
  const sideBefore = await trunk(page, 'side');
  if (!(sideBefore && sideBefore.len > 15 && Math.abs(sideBefore.dx) < 0.35 * sideBefore.len && sideBefore.dy < 0)) {
    fail(`standing or walking, the side view's trunk is not near vertical: ${JSON.stringify(sideBefore)}`);
  }

  // c. The fall.
  const fell = await fallAndLying(page, subjectId, readyFile);

  // d. Acknowledge, then the screenshots.
  const ackText = await acknowledge(page, base, token, fell.fall, label);
  await page.waitForTimeout(300);
  await screenshots(page, shot);

  // e. A zone drawn and deleted by the admin.
  const zone = await drawZone(browser, base, token, siteId, floorFacts.floor);

  // f. History.
  const history = await historyMarks(page, subjectId, fell.fall.id, shot);

  // g.
  if (foreign.length) fail(`the page made requests outside ${origin}: ${foreign.join(', ')}`);
  if (pageErrors.length) fail(`the page threw: ${pageErrors.join(' | ')}`);

  console.log(
    JSON.stringify({
      ok: true,
      alert_latency_ms: Math.round(fell.latency),
      fall_alert_id: Number(fell.fall.id),
      lying_alert_id: Number(fell.lying.id),
      lying_after_fall_ms: Math.round(fell.lying.seenAt - fell.fall.seenAt),
      floors: floorFacts.floors,
      floor_options: floorFacts.options,
      posture_before: upright,
      side_trunk_before: sideBefore,
      posture_after: fell.posture,
      side_trunk_after: fell.side,
      front_trunk_after: fell.front,
      beeps: fell.beeps,
      marker_alarm: fell.marker.alarm,
      acknowledged: ackText,
      zone,
      history,
      screenshots: ['alerts.png', 'posture.png', 'plan.png', 'history-alerts.png'].map(shot),
    }),
  );
}

const state = { browser: null, page: null, shotDir: null };
try {
  await main(state);
  await state.browser.close();
  process.exit(0);
} catch (err) {
  const msg = err instanceof Failure ? err.message : err && err.stack ? err.stack : String(err);
  console.error(`alerts.mjs: FAILED: ${msg}`);
  if (state.page && state.shotDir) {
    const p = path.join(state.shotDir, 'alerts-failure.png');
    await state.page.screenshot({ path: p, fullPage: true }).then(
      () => console.error(`alerts.mjs: the page at the failure: ${p}`),
      () => {},
    );
  }
  if (state.browser) await state.browser.close().catch(() => {});
  process.exit(1);
}
