// The dashboard in a real browser (Debian's Chromium through playwright-core; never a download).
//
// Environment:
//   BASE_URL       the service, e.g. http://127.0.0.1:8080
//   TOKEN          an admin token
//   SUBJECT_ID     a subject whose gateway streams a real trial right now, at about real time,
//                  for at least ~20 s more
//   EVALUATION_ID  a finished evaluation of that subject
//   SHOT_DIR       where the screenshots go (default: the current directory)
//   CHROMIUM       the browser (default /usr/bin/chromium)
//
// Checks, stopping at the first failure (exit code 1, a message on stderr):
//   a. with no token the page asks to sign in; a wrong token is "not valid"      signin.png
//   b. signed in, the live marker of SUBJECT_ID moves and matches GET .../position
//      (same seq) within 1 cm, with the same sigma_m, cov and novel; following it works; the
//      halo drawn around it has the radius sigma_m (in px: sigma_m times the view's scale) and
//      its ellipse's semi-axes have that RMS                                          live.png
//   c. #/evaluations/EVALUATION_ID: one table row per session, the error plot has
//      2 series with points, the trajectory plot 3                                 evaluation.png
//   f. the history page loads the subject's track and replays it (marker moves), marking the
//      runs of novel estimates on the timeline                                     history.png
//   h. a stored session without positions (one of the subject's, positions stripped, uploaded
//      as JSON) tracked from the history page: the job finishes, its path is drawn on the
//      floor plan (as many frames as GET /jobs/{id}/track gives, the same extent), the result
//      is listed, a CSV download works and GeoJSON without an origin shows the server's error
//                                                                                  track.png
//   g. models: the method column (manifold for version 1), a hybrid training job from the page
//      finishes and is listed as hybrid, another version activated                models.png
//   d. an invalid session upload shows the server's own error message            upload-error.png
//   e. no request of the page leaves BASE_URL's origin
// and prints one JSON line {"ok": true, ...}.

import { Failure, env, fail, launchChromium } from './common.mjs';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';

const WAIT_MS = 15000;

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

async function text(page, selector) {
  return (await page.locator(selector).textContent()) || '';
}

async function main(state) {
  const base = env('BASE_URL').replace(/\/+$/, '');
  const token = env('TOKEN');
  const subjectId = String(Number(env('SUBJECT_ID')));
  const evaluationId = String(Number(env('EVALUATION_ID')));
  const shotDir = env('SHOT_DIR', '.');
  fs.mkdirSync(shotDir, { recursive: true });
  state.shotDir = shotDir;
  const shot = (name) => path.join(shotDir, name);
  const browser = await launchChromium();
  state.browser = browser;
  const context = await browser.newContext({ viewport: { width: 1440, height: 900 } });

  // e. The network log, over the whole run.
  const origin = new URL(base).origin;
  const wsOrigin = origin.replace(/^http/, 'ws');
  const requests = [];
  const foreign = [];
  const note = (kind, url, allowed) => {
    if (url.startsWith('data:') || url.startsWith('blob:')) return;
    requests.push(url);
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

  // a. No token: the sign-in; a wrong token: "not valid".
  await page.goto(`${base}/`);
  const noToken = await page.evaluate(() => localStorage.getItem('posetrack.token'));
  if (noToken) fail('a fresh browser context already has a token in localStorage');
  await waitFor(
    page,
    '#auth-message does not say "Sign in" when no token is stored',
    () => {
      const m = document.getElementById('auth-message');
      return m && !m.hidden && m.textContent.includes('Sign in');
    },
  );
  if (!(await page.locator('#signin').isVisible())) fail('#signin is not shown without a token');
  await page.screenshot({ path: shot('signin.png') });

  await page.fill('#token-input', 'pt_this_token_does_not_exist_0000');
  await page.click('#signin-button');
  await waitFor(page, 'a wrong token does not give a "not valid" message in #auth-message', () => {
    const m = document.getElementById('auth-message');
    return m && !m.hidden && m.textContent.includes('not valid');
  });
  if (!(await page.locator('#signin').isVisible())) fail('#signin is not shown after a wrong token');

  // b. Sign in; the live view.
  await page.fill('#token-input', token);
  await page.click('#signin-button');
  await waitFor(page, 'signing in with TOKEN did not show the dashboard', () => {
    const app = document.getElementById('app');
    return app && !app.hidden && document.getElementById('signin').hidden;
  });
  const stored = await page.evaluate(() => localStorage.getItem('posetrack.token'));
  if (stored !== token) fail('the token is not kept in localStorage under posetrack.token');
  if (!page.url().includes('#/live')) await page.evaluate(() => (location.hash = '#/live'));
  await waitFor(page, 'the live view (#view-live) is not shown', () => {
    const v = document.getElementById('view-live');
    return v && !v.hidden;
  });

  const readMarker = () =>
    page.evaluate((id) => {
      const m = window.posetrack && window.posetrack.markers && window.posetrack.markers[id];
      return m
        ? {
            x: m.x,
            y: m.y,
            z: m.z,
            heading: m.heading,
            t: m.t,
            seq: m.seq,
            sigma_m: m.sigma_m,
            cov: m.cov,
            novel: m.novel,
            halo: m.halo || null,
          }
        : null;
    }, subjectId);
  await waitFor(
    page,
    `no marker for subject ${subjectId} in window.posetrack.markers`,
    (id) => !!(window.posetrack && window.posetrack.markers && window.posetrack.markers[id]),
    subjectId,
  );
  const m1 = await readMarker();
  await page.waitForTimeout(1000);
  const m2 = await readMarker();
  if (m1.x === m2.x && m1.y === m2.y) {
    fail(`the marker of subject ${subjectId} did not move in 1 s (seq ${m1.seq} then ${m2.seq}, x ${m1.x}, y ${m1.y})`);
  }

  // Compare with GET /position once both are on the same estimate.
  let match = null;
  let lastTry = null;
  for (let i = 0; i < 12 && !match; i++) {
    const before = await readMarker();
    const pos = await apiCall(base, token, `/subjects/${subjectId}/position`);
    if (pos.status !== 200) fail(`GET /subjects/${subjectId}/position: HTTP ${pos.status} ${JSON.stringify(pos.body)}`);
    const after = await readMarker();
    const p = pos.body;
    lastTry = { marker_seq: [before.seq, after.seq], position_seq: p.seq };
    if (after.seq === p.seq) match = { marker: after, position: p };
    else if (before.seq === p.seq) match = { marker: before, position: p };
    else await page.waitForTimeout(20 * (i % 3));
  }
  if (!match) fail(`the marker and GET .../position never showed the same seq: ${JSON.stringify(lastTry)}`);
  const dx = Math.abs(match.marker.x - match.position.x);
  const dy = Math.abs(match.marker.y - match.position.y);
  if (!(dx <= 0.01 && dy <= 0.01)) {
    fail(
      `at seq ${match.position.seq} the marker is at (${match.marker.x}, ${match.marker.y}) but the service says ` +
        `(${match.position.x}, ${match.position.y})`,
    );
  }
  // The uncertainty the page holds is the service's, for the same estimate.
  if (match.marker.sigma_m !== match.position.sigma_m || match.marker.novel !== match.position.novel) {
    fail(
      `at seq ${match.position.seq} the page has sigma_m ${match.marker.sigma_m}, novel ${match.marker.novel} ` +
        `but the service says ${match.position.sigma_m}, ${match.position.novel}`,
    );
  }
  if (JSON.stringify(match.marker.cov) !== JSON.stringify(match.position.cov)) {
    fail(`at seq ${match.position.seq} the page's cov ${JSON.stringify(match.marker.cov)} is not the service's ${JSON.stringify(match.position.cov)}`);
  }
  const li = page.locator(`#subject-list li[data-subject-id="${subjectId}"]`);
  if ((await li.count()) !== 1) fail(`#subject-list has no single li[data-subject-id="${subjectId}"]`);
  await li.click();
  await waitFor(
    page,
    `clicking the subject's list item did not give it the class "following"`,
    (id) => {
      const el = document.querySelector(`#subject-list li[data-subject-id="${id}"]`);
      return el && el.classList.contains('following');
    },
    subjectId,
  );
  const liXY = await li.evaluate((el) => [Number(el.dataset.x), Number(el.dataset.y)]);
  if (!liXY.every(Number.isFinite)) fail('the subject list item has no numeric data-x and data-y');
  await page.waitForTimeout(1500);
  // The halo of the followed (so on-screen) subject: drawn for the estimate the marker shows,
  // with the radius sigma_m at the view's scale.
  const haloAt = await waitFor(
    page,
    'no uncertainty halo (sigma_m > 0) drawn for the followed subject (window.posetrack.markers[id].halo)',
    (id) => {
      // A stream's first estimate has sigma 0 (its start is known): wait for a later one.
      const m = window.posetrack.markers[id];
      return m && m.halo && m.halo.seq === m.seq && m.halo.sigma_m > 0
        ? { ...m.halo, marker_sigma: m.sigma_m }
        : null;
    },
    subjectId,
  );
  if (haloAt.sigma_m !== haloAt.marker_sigma) fail(`the halo's sigma_m is not the marker's: ${JSON.stringify(haloAt)}`);
  const wantPx = haloAt.sigma_m * haloAt.scale;
  if (!(Math.abs(haloAt.rPx - wantPx) <= 1e-9 * Math.max(1, wantPx))) {
    fail(`the halo's radius is ${haloAt.rPx} px, not sigma_m x scale = ${wantPx} px: ${JSON.stringify(haloAt)}`);
  }
  // The walk has been tracked for seconds: the model's error model gives a non-zero sigma.
  if (!(haloAt.sigma_m > 0 && haloAt.rPx > 0)) fail(`no uncertainty halo: ${JSON.stringify(haloAt)}`);
  {
    const rms = Math.sqrt((haloAt.aPx ** 2 + haloAt.bPx ** 2) / 2);
    if (!(Math.abs(rms - wantPx) <= 1e-6 * wantPx)) {
      fail(`the halo ellipse's semi-axes ${haloAt.aPx}, ${haloAt.bPx} px do not have the RMS ${wantPx} px`);
    }
  }
  const stats = await page.evaluate(() => ({ ...window.posetrack.stats }));
  if (!(stats.frames > 0 && stats.messages > 0)) fail(`the live view drew nothing: ${JSON.stringify(stats)}`);
  await page.screenshot({ path: shot('live.png') });

  // c. An evaluation, opened directly.
  const ev = await apiCall(base, token, `/evaluations/${evaluationId}`);
  if (ev.status !== 200) fail(`GET /evaluations/${evaluationId}: HTTP ${ev.status} ${JSON.stringify(ev.body)}`);
  const sessionIds = ev.body.result.sessions.map((s) => s.session_id);
  await page.evaluate((id) => (location.hash = `#/evaluations/${id}`), evaluationId);
  await waitFor(
    page,
    `#evaluation-table does not show one row per session (${sessionIds.length})`,
    (n) => {
      const res = document.getElementById('evaluation-result');
      const rows = document.querySelectorAll('#evaluation-table tbody tr[data-session-id]');
      return res && !res.hidden && rows.length === n;
    },
    sessionIds.length,
  );
  const rowIds = await page.$$eval('#evaluation-table tbody tr[data-session-id]', (rows) =>
    rows.map((r) => Number(r.dataset.sessionId)),
  );
  if (JSON.stringify(rowIds) !== JSON.stringify(sessionIds)) {
    fail(`#evaluation-table rows are sessions ${JSON.stringify(rowIds)}, the evaluation has ${JSON.stringify(sessionIds)}`);
  }
  const plots = await waitFor(
    page,
    'window.posetrack.plots does not show the error plot with 2 series and the trajectory plot with 3, with points',
    () => {
      const p = window.posetrack && window.posetrack.plots;
      if (!p || !p.error || !p.trajectory) return null;
      const ok = p.error.series === 2 && p.error.points > 0 && p.trajectory.series === 3 && p.trajectory.points > 0;
      return ok ? { error: { ...p.error }, trajectory: { ...p.trajectory } } : null;
    },
  );
  for (const id of ['plot-error', 'plot-trajectory']) {
    if ((await page.locator(`#${id} canvas`).count()) < 1) fail(`#${id} has no canvas`);
  }
  await page.waitForTimeout(300);
  await page.screenshot({ path: shot('evaluation.png'), fullPage: true });

  // h (setup). A session without ground truth: one of the subject's with its positions stripped.
  const storedSessions = await apiCall(base, token, `/subjects/${subjectId}/sessions`);
  const withGt = (storedSessions.body || []).find((x) => x.has_ground_truth);
  if (!withGt) fail(`subject ${subjectId} has no session with positions to strip`);
  const bareFrames = await apiCall(base, token, `/subjects/${subjectId}/sessions/${withGt.id}/frames?format=json`);
  if (bareFrames.status !== 200) fail(`GET .../sessions/${withGt.id}/frames: HTTP ${bareFrames.status}`);
  const bare = bareFrames.body;
  bare.name = `${bare.name}-no-positions`;
  delete bare.initial_heading;
  for (const f of bare.frames) delete f.position;
  const upBare = await apiCall(base, token, `/subjects/${subjectId}/sessions`, {
    method: 'POST',
    headers: { 'Content-Type': 'application/json' },
    body: JSON.stringify(bare),
  });
  if (upBare.status !== 201 || upBare.body.sessions[0].has_ground_truth) {
    fail(`uploading the session without positions gave HTTP ${upBare.status} ${JSON.stringify(upBare.body)}`);
  }
  const bareId = upBare.body.sessions[0].id;

  // f. History and replay: the subject's stored track loads (as many points as GET .../track
  // gives), and playing it at 10x moves the replay marker along it.
  const track = await apiCall(base, token, `/subjects/${subjectId}/track?max_points=5000`);
  if (track.status !== 200) fail(`GET .../track gave HTTP ${track.status}`);
  await page.evaluate(() => (location.hash = '#/history'));
  await waitFor(page, 'the history page (#history-subject) has no subjects', () =>
    document.querySelectorAll('#history-subject option').length > 0,
  );
  await page.selectOption('#history-subject', subjectId);
  await page.click('#history-load');
  const loaded = await waitFor(
    page,
    'the history page did not load the track',
    (n) => {
      const h = window.posetrack.history;
      return h && h.points >= n ? h : null;
    },
    Math.min(track.body.points.length, 5000),
  );
  if (loaded.points < 2) fail(`the history page loaded ${loaded.points} points`);
  await page.selectOption('#replay-speed', '10');
  await page.click('#replay-play');
  await page.waitForTimeout(1500);
  const replayed = await page.evaluate(() => window.posetrack.history);
  if (!(replayed.replayT > 1)) fail(`the replay did not advance: ${JSON.stringify(replayed)}`);
  if (Math.hypot(replayed.x - loaded.x, replayed.y - loaded.y) < 1e-6) {
    fail(`the replay marker did not move: ${JSON.stringify(loaded)} -> ${JSON.stringify(replayed)}`);
  }
  // Novel runs: as many marks under the slider as intervals, each inside the loaded time range.
  if (!Array.isArray(replayed.novelIntervals)) fail(`no novelIntervals in window.posetrack.history`);
  const marks = await page.locator('#replay-novel span').count();
  if (marks !== replayed.novelIntervals.length) {
    fail(`${replayed.novelIntervals.length} novel intervals but ${marks} marks under the slider`);
  }
  if (replayed.novel > 0 && !replayed.novelIntervals.length) fail(`novel points without an interval: ${JSON.stringify(replayed)}`);
  if (!(typeof replayed.sigmaM === 'number' && replayed.sigmaM >= 0)) fail(`the replay has no sigma: ${JSON.stringify(replayed)}`);
  await page.screenshot({ path: shot('history.png') });
  const history = {
    points: loaded.points,
    total: loaded.total,
    replay_t: replayed.replayT,
    novel: replayed.novel,
    novel_intervals: replayed.novelIntervals.length,
    sigma_m: replayed.sigmaM,
  };

  // h. Track the session without positions from the history page.
  await waitFor(
    page,
    `#track-session has no option for the session without positions (#${bareId})`,
    (id) => !!document.querySelector(`#track-session option[value="${id}"]`),
    bareId,
  );
  await page.selectOption('#track-session', String(bareId));
  await page.click('#track-submit');
  await waitFor(
    page,
    'the track job started from the history page did not finish (#track-progress data-status)',
    () => {
      const p = document.getElementById('track-progress');
      if (p.dataset.status === 'failed') return true;
      return p.dataset.status === 'done';
    },
    undefined,
    60000,
  );
  const trackStatus = await page.evaluate(() => document.getElementById('track-progress').dataset.status);
  if (trackStatus !== 'done') fail(`the track job failed: ${await text(page, '#track-error')}`);
  const drawn = await waitFor(
    page,
    'the track result was not drawn on the history floor plan (window.posetrack.history.source "track")',
    () => {
      const h = window.posetrack.history;
      return h && h.source === 'track' && h.points > 1 ? { ...h } : null;
    },
  );
  const result = await apiCall(base, token, `/jobs/${drawn.jobId}/track?format=json`);
  if (result.status !== 200) fail(`GET /jobs/${drawn.jobId}/track: HTTP ${result.status} ${JSON.stringify(result.body)}`);
  const rp = result.body.points;
  if (drawn.total !== rp.length) fail(`the page drew a track of ${drawn.total} frames, the result has ${rp.length}`);
  const xs = rp.map((p) => p.x);
  const ys = rp.map((p) => p.y);
  const extent = Math.hypot(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys));
  if (!(extent > 0.1) || Math.abs(drawn.extent - extent) > 1e-6) {
    fail(`the drawn path spans ${drawn.extent} m, the result ${extent} m`);
  }
  await waitFor(
    page,
    `#track-results has no row for job ${drawn.jobId}`,
    (id) => !!document.querySelector(`#track-results tr[data-job-id="${id}"]`),
    drawn.jobId,
  );
  const [csvDownload] = await Promise.all([
    page.waitForEvent('download', { timeout: WAIT_MS }),
    page.click(`#track-results button.download[data-job-id="${drawn.jobId}"][data-format="csv"]`),
  ]);
  if (!csvDownload.suggestedFilename().endsWith('-track.csv')) {
    fail(`the CSV download is named ${csvDownload.suggestedFilename()}`);
  }
  await page.click(`#track-results button.download[data-job-id="${drawn.jobId}"][data-format="geojson"]`);
  await waitFor(page, '#track-results-error does not show the server\'s "GeoJSON needs ... origin" message', () => {
    const e = document.getElementById('track-results-error');
    return e && !e.hidden && e.textContent.includes('GeoJSON needs');
  });
  await page.waitForTimeout(300);
  await page.screenshot({ path: shot('track.png'), fullPage: true });
  const tracked = { job: drawn.jobId, frames: drawn.total, extent_m: drawn.extent, csv: csvDownload.suggestedFilename() };

  // g. Models: the versions table, a training job started from the page with its progress bar,
  // and activating another version.
  await page.evaluate(() => (location.hash = '#/models'));
  await waitFor(page, 'the models page (#models-subject) has no subjects', () =>
    document.querySelectorAll('#models-subject option').length > 0,
  );
  await page.selectOption('#models-subject', subjectId);
  await waitFor(page, 'the models table does not list version 1', () =>
    document.querySelector('#models-table tr[data-version="1"]'),
  );
  const method1 = await text(page, '#models-table tr[data-version="1"] td.method');
  if (method1 !== 'manifold') fail(`the models table shows method ${JSON.stringify(method1)} for version 1, not manifold`);
  await waitFor(page, 'no sessions to train on in #train-sessions', () =>
    document.querySelectorAll('#train-sessions input[name="train-session"]').length >= 2,
  );
  const boxes = page.locator('#train-sessions input[name="train-session"]');
  await boxes.nth(0).check();
  await boxes.nth(1).check();
  await page.selectOption('#train-method', 'hybrid');
  await page.click('#train-submit');
  await waitFor(
    page,
    'the training job started from the page did not finish (#train-progress data-status)',
    () => document.getElementById('train-progress').dataset.status === 'done',
    undefined,
    60000,
  );
  await waitFor(page, 'the models table does not list the new version 2', () =>
    document.querySelector('#models-table tr[data-version="2"]'),
  );
  const method2 = await text(page, '#models-table tr[data-version="2"] td.method');
  const v2 = await apiCall(base, token, `/subjects/${subjectId}/models/2`);
  if (method2 !== 'hybrid' || v2.body.method !== 'hybrid') {
    fail(`version 2, trained as hybrid from the page, shows ${JSON.stringify(method2)} (the API: ${JSON.stringify(v2.body.method)})`);
  }
  await page.click('#models-table button.activate[data-version="1"]');
  let activeV = null;
  for (let i = 0; i < 50 && activeV !== 1; i++) {
    await page.waitForTimeout(100);
    const models = await apiCall(base, token, `/subjects/${subjectId}/models`);
    const a = (models.body || []).find((m) => m.active);
    activeV = a ? a.version : null;
  }
  if (activeV !== 1) fail(`activating version 1 from the page left version ${activeV} active`);
  await page.screenshot({ path: shot('models.png'), fullPage: true });

  // d. A bad upload: the server's message, next to the form.
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), 'posetrack-upload-'));
  const badName = 'bad-times.json';
  const badFile = path.join(tmp, badName);
  const frames = [];
  for (let i = 0; i < 12; i++) {
    frames.push({ t: i === 2 ? 0.005 : i * 0.01, position: [0.01 * i, 0, 1], orientations: [{ quat: [1, 0, 0, 0] }] });
  }
  const badSession = {
    format_version: 1,
    name: 'bad-times',
    devices: [{ name: 'pelvis', segment: 'pelvis', euler: 'ZYX' }],
    heading_device: 'pelvis',
    frames,
  };
  fs.writeFileSync(badFile, JSON.stringify(badSession));
  const form = new FormData();
  form.append('noise', 'mems');
  form.append('seed', '0');
  form.append('file', new Blob([fs.readFileSync(badFile)], { type: 'application/json' }), badName);
  const direct = await apiCall(base, token, `/subjects/${subjectId}/sessions`, { method: 'POST', body: form });
  if (direct.status !== 400 || !direct.body || !direct.body.error) {
    fail(`the invalid session posted from Node gave HTTP ${direct.status} ${JSON.stringify(direct.body)}, not a 400 error`);
  }
  const serverMessage = direct.body.error.message;

  await page.evaluate(() => (location.hash = '#/sessions'));
  await waitFor(page, 'the sessions page (#view-sessions) is not shown', () => {
    const v = document.getElementById('view-sessions');
    return v && !v.hidden && document.querySelectorAll('#sessions-subject option').length > 0;
  });
  await page.selectOption('#sessions-subject', subjectId);
  await page.setInputFiles('#upload-file', badFile);
  await page.selectOption('#upload-noise', 'mems');
  await page.click('#upload-submit');
  const shown = await waitFor(
    page,
    `#upload-error does not show the server's message "${serverMessage}"`,
    (msg) => {
      const e = document.getElementById('upload-error');
      return e && !e.hidden && e.textContent.includes(msg) ? e.textContent : null;
    },
    serverMessage,
  );
  const details = direct.body.error.details || {};
  for (const k of ['field', 'frame_index']) {
    if (details[k] !== undefined && !shown.includes(String(details[k]))) {
      fail(`#upload-error does not show details.${k} (${details[k]}): ${shown}`);
    }
  }
  await page.screenshot({ path: shot('upload-error.png'), fullPage: true });
  fs.rmSync(tmp, { recursive: true, force: true });

  // e. Nothing outside the server.
  if (foreign.length) fail(`the page made requests outside ${origin}: ${foreign.join(', ')}`);
  if (pageErrors.length) fail(`the page threw: ${pageErrors.join(' | ')}`);

  console.log(
    JSON.stringify({
      ok: true,
      requests: requests.length,
      marker: match.marker,
      halo: haloAt,
      position_seq: match.position.seq,
      position_error_m: Math.hypot(dx, dy),
      live_stats: stats,
      evaluation_sessions: sessionIds.length,
      plots,
      upload_error: serverMessage,
      history,
      tracked,
      screenshots: ['signin.png', 'live.png', 'evaluation.png', 'history.png', 'track.png', 'models.png', 'upload-error.png'].map(shot),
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
  console.error(`dashboard.mjs: FAILED: ${msg}`);
  if (state.page && state.shotDir) {
    const p = path.join(state.shotDir, 'dashboard-failure.png');
    await state.page.screenshot({ path: p, fullPage: true }).then(
      () => console.error(`dashboard.mjs: the page at the failure: ${p}`),
      () => {},
    );
  }
  if (state.browser) await state.browser.close().catch(() => {});
  process.exit(1);
}
