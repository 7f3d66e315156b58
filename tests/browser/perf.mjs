// The live view under load, in a real browser (Debian's Chromium through playwright-core).
//
// Environment:
//   BASE_URL    the service, e.g. http://127.0.0.1:8080
//   TOKEN       an operator, analyst or admin token
//   DURATION_S  how long to sample after a 2 s warm-up (default 10)
//   SHOT_DIR    where live-20.png goes (default: the current directory)
//   CHROMIUM    the browser (default /usr/bin/chromium)
//   MIN_SUBJECTS  markers needed (default 20)
//
// While (the harness guarantees) 20 subjects stream at 100 Hz each, opens #/live and samples
// window.posetrack.stats; prints one JSON line
//   {"ok": true, "fps": ..., "latency_p50_ms": ..., "latency_p95_ms": ..., "messages_per_s": ..., "subjects": N}
// and exits 1 when fewer than MIN_SUBJECTS markers were seen.

import { Failure, env, fail, launchChromium } from './common.mjs';
import fs from 'node:fs';
import path from 'node:path';

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function main(state) {
  const base = env('BASE_URL').replace(/\/+$/, '');
  const token = env('TOKEN');
  const durationS = Number(env('DURATION_S', '10'));
  const minSubjects = Number(env('MIN_SUBJECTS', '20'));
  const shotDir = env('SHOT_DIR', '.');
  if (!(durationS > 0)) fail(`DURATION_S must be a positive number, not ${process.env.DURATION_S}`);
  fs.mkdirSync(shotDir, { recursive: true });
  state.shotDir = shotDir;
  const browser = await launchChromium();
  state.browser = browser;
  const context = await browser.newContext({ viewport: { width: 1440, height: 900 } });
  await context.addInitScript((t) => {
    try {
      localStorage.setItem('posetrack.token', t);
    } catch {
      // storage not ready on about:blank
    }
  }, token);
  const page = await context.newPage();
  state.page = page;
  const pageErrors = [];
  page.on('pageerror', (e) => pageErrors.push(e.message));

  await page.goto(`${base}/#/live`);
  try {
    await page.waitForFunction(
      () => {
        const app = document.getElementById('app');
        return app && !app.hidden && window.posetrack && window.posetrack.stats.messages > 0;
      },
      null,
      { timeout: 15000, polling: 100 },
    );
  } catch {
    const msg = await page.locator('#auth-message').textContent().catch(() => '');
    fail(`the live view received no message in 15 s${msg ? ` (the page says: ${msg.trim()})` : ''}`);
  }
  await sleep(2000); // warm-up

  const read = () =>
    page.evaluate(() => {
      const s = window.posetrack.stats;
      const markers = window.posetrack.markers;
      return {
        now: performance.now(),
        fps: s.fps,
        frames: s.frames,
        messages: s.messages,
        p50: s.latencyP50Ms,
        p95: s.latencyP95Ms,
        missed: s.missed || 0,
        drawMs: s.drawMs,
        seqs: Object.fromEntries(Object.entries(markers).map(([id, m]) => [id, m.seq])),
      };
    });
  const first = await read();
  const samples = [];
  const end = Date.now() + durationS * 1000;
  while (Date.now() < end) {
    await sleep(Math.min(500, Math.max(0, end - Date.now())));
    samples.push(await read());
  }
  const last = samples.length ? samples[samples.length - 1] : await read();
  const dt = (last.now - first.now) / 1000;
  const moved = Object.keys(last.seqs).filter((id) => last.seqs[id] !== first.seqs[id]).length;
  const p50s = samples.map((s) => s.p50).filter((v) => typeof v === 'number');
  const p95s = samples.map((s) => s.p95).filter((v) => typeof v === 'number');
  const median = (a) => {
    if (!a.length) return null;
    const b = a.slice().sort((x, y) => x - y);
    return b[Math.floor((b.length - 1) / 2)];
  };
  const round = (v, d = 2) => (typeof v === 'number' ? Number(v.toFixed(d)) : v);
  await page.screenshot({ path: path.join(shotDir, 'live-20.png') });

  const subjects = Object.keys(last.seqs).length;
  const result = {
    ok: subjects >= minSubjects,
    fps: round((last.frames - first.frames) / dt, 1),
    latency_p50_ms: round(median(p50s)),
    latency_p95_ms: round(median(p95s)),
    latency_p95_ms_max: round(p95s.length ? Math.max(...p95s) : null),
    messages_per_s: round((last.messages - first.messages) / dt, 1),
    subjects,
    subjects_moving: moved,
    skipped_estimates: last.missed - first.missed,
    duration_s: round(dt, 2),
    fps_window_min: round(Math.min(...samples.map((s) => s.fps)), 1),
    draw_ms: round(median(samples.map((s) => s.drawMs).filter((v) => typeof v === 'number'))),
    page_errors: pageErrors,
    screenshot: path.join(shotDir, 'live-20.png'),
  };
  console.log(JSON.stringify(result));
  if (subjects < minSubjects) fail(`only ${subjects} markers were seen, ${minSubjects} expected`);
  if (pageErrors.length) fail(`the page threw: ${pageErrors.join(' | ')}`);
}

const state = { browser: null, page: null, shotDir: null };
try {
  await main(state);
  await state.browser.close();
  process.exit(0);
} catch (err) {
  const msg = err instanceof Failure ? err.message : err && err.stack ? err.stack : String(err);
  console.error(`perf.mjs: FAILED: ${msg}`);
  if (state.browser) await state.browser.close().catch(() => {});
  process.exit(1);
}
