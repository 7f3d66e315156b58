// History and replay (#/history): a subject's stored estimates over a sample-time range, drawn on
// the same floor plan as the live view and replayed with a time slider, play/pause and speed, the
// view following the marker. The same floor plan shows a track result of a stored session (the
// tracks panel below it, tracks.js), replayed alike. The replayed marker carries the estimate's
// uncertainty halo; the runs of novel estimates (posture changes unlike the model's training) are
// marked in orange on the path and under the time slider.
//
// Issue 13: the subject's alerts (GET /alerts?subject_id=) are marked on the timeline at their
// stream times (started_t to ended_t, coloured by kind; a click replays from there) and on the
// map at their positions; a site's plan and zones go under the path as on the live view, and
// with a floor chosen the replayed marker fades while it is on another floor.

import { api } from './api.js';
import { probe } from './probe.js';
import { FloorView, NOVEL_COLOUR } from './floor.js';
import { initTracks, refreshTracks } from './tracks.js';
import { el, num, duration, subjectColour, say } from './util.js';
import { SitePicker, loadSites } from './plans.js';
import { KIND_COLOUR, ALARM_KINDS, kindText } from './alerts.js';
import {
  loadSubjects,
  fillSubjectSelect,
  setCurrentSubject,
  onSubjects,
  subjectById,
} from './subjects.js';

const MAX_POINTS = 5000;
const STREAM_GAP_S = 0.5; // replay time between two streams

let initialised = false;
let active = false;
let view;
let picker = null;
let fitPlan = false;
const $ = {};
const OTHER_FLOOR_ALPHA = 0.3;

// {points, tl, drawIndex, subjectId, total, source: 'history' | 'track', jobId, extent}
let track = null;
let replayT = 0; // replay time, seconds from the start of the loaded track
let playing = false;
let lastTick = 0;
let rafId = 0;
let drawQueued = false;

function requestDraw() {
  if (drawQueued || !active) return;
  drawQueued = true;
  rafId = requestAnimationFrame(tick);
}

/** The replay timeline: sample-time steps inside a stream, a short pause between streams. */
function timeline(points) {
  const n = points.length;
  const xs = new Float64Array(n);
  const ys = new Float64Array(n);
  const hs = new Float64Array(n);
  const ts = new Float64Array(n);
  const T = new Float64Array(n);
  const sg = new Float64Array(n);
  for (let i = 0; i < n; i++) {
    const p = points[i];
    xs[i] = p.x;
    ys[i] = p.y;
    hs[i] = p.heading;
    ts[i] = p.t;
    sg[i] = Number(p.sigma_m) || 0;
    if (i > 0) {
      const same = p.stream_id === points[i - 1].stream_id;
      const dt = p.t - points[i - 1].t;
      T[i] = T[i - 1] + (same && dt > 0 ? dt : STREAM_GAP_S);
    }
  }
  // Plain arrays with NaN between streams, for drawing.
  const px = [];
  const py = [];
  for (let i = 0; i < n; i++) {
    if (i > 0 && points[i].stream_id !== points[i - 1].stream_id) {
      px.push(NaN);
      py.push(NaN);
    }
    px.push(xs[i]);
    py.push(ys[i]);
  }
  return { xs, ys, hs, ts, T, sg, px, py, novel: novelRuns(points) };
}

/**
 * The runs of consecutive novel points of one stream, as index ranges [first, last]: the
 * interval ending at a novel point was unlike training, so a run's mark starts at the point
 * before its first (when that is of the same stream).
 */
function novelRuns(points) {
  const runs = [];
  let start = -1;
  for (let i = 0; i <= points.length; i++) {
    const p = points[i];
    const novel = !!(p && p.novel);
    const cont = novel && start >= 0 && p.stream_id === points[i - 1].stream_id;
    if (start >= 0 && !cont) {
      runs.push([start, i - 1]);
      start = -1;
    }
    if (novel && start < 0) {
      start = i > 0 && points[i - 1].stream_id === p.stream_id ? i - 1 : i;
    }
  }
  return runs;
}

/** The index i with T[i] <= t < T[i+1]. */
function indexAt(T, t) {
  let lo = 0;
  let hi = T.length - 1;
  if (t <= T[0]) return 0;
  if (t >= T[hi]) return hi;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (T[mid] <= t) lo = mid;
    else hi = mid;
  }
  return lo;
}

function angleLerp(a, b, f) {
  let d = b - a;
  while (d > Math.PI) d -= 2 * Math.PI;
  while (d < -Math.PI) d += 2 * Math.PI;
  return a + d * f;
}

/** The interpolated state at replay time t. */
function stateAt(t) {
  const { T, xs, ys, hs, ts } = track.tl;
  const i = indexAt(T, t);
  const j = Math.min(i + 1, T.length - 1);
  const sameStream = track.points[i].stream_id === track.points[j].stream_id;
  const f = j > i && sameStream && T[j] > T[i] ? Math.min(1, Math.max(0, (t - T[i]) / (T[j] - T[i]))) : 0;
  return {
    i,
    x: xs[i] + (xs[j] - xs[i]) * f,
    y: ys[i] + (ys[j] - ys[i]) * f,
    heading: angleLerp(hs[i], hs[j], f),
    t: ts[i] + (ts[j] - ts[i]) * f,
    sigma: track.tl.sg[i] + (track.tl.sg[j] - track.tl.sg[i]) * f,
    point: track.points[i],
  };
}

function drawSite() {
  const entry = picker.planEntry();
  view.setPlan(entry.state === 'ready' ? entry.plan : null);
  if (fitPlan && entry.state !== 'loading') {
    fitPlan = false;
    const b = view.planBounds();
    if (b && (!track || !track.points.length)) view.fit(b.minX, b.maxX, b.minY, b.maxY, { margin: 0.04, minSpan: 4 });
  }
  return entry;
}

/** The alerts on the timeline, as diamonds at their positions (those on the chosen floor). */
function drawAlertMarks() {
  if (!track || !track.alerts) return;
  for (const a of track.alerts) {
    if (a.T === null || !picker.onFloor(a.position[2])) continue;
    // Labelled while the replay is at it (many alerts at one place would hide each other).
    const now = replayT >= a.T - 1 && replayT <= (a.TEnd === null ? a.T : a.TEnd) + 1;
    view.alertMark(a.position[0], a.position[1], KIND_COLOUR[a.kind] || '#dc2626', now ? kindText(a) : '');
  }
}

function draw() {
  const entry = drawSite();
  if (!view.begin()) return;
  $.canvas.dataset.plan = entry.state === 'ready' ? (view.planDrawn ? 'drawn' : 'off-screen') : entry.state;
  view.zones(picker.zones());
  if (!track || !track.points.length) {
    view.note(track ? 'No estimates in this range.' : 'Choose a subject and load its track.');
    view.end();
    return;
  }
  const colour = subjectColour(track.subjectId);
  const { px, py } = track.tl;
  view.polyline(px, py, 0, px.length, { colour: '#94a3b8', width: 1.5, alpha: 0.9 });
  const s = stateAt(replayT);
  // The part already replayed: the indices up to s.i in the NaN-broken arrays.
  const k = track.drawIndex[s.i] + 1;
  view.polyline(px, py, 0, k, { colour, width: 2.5, alpha: 1 });
  if (k > 0) view.polyline([px[k - 1], s.x], [py[k - 1], s.y], 0, 2, { colour, width: 2.5 });
  // The novel runs on top, in the drawing arrays' indices (a run never crosses a stream).
  for (const [a, b] of track.tl.novel) {
    const da = track.drawIndex[a];
    const db = track.drawIndex[b];
    if (db > da) view.polyline(px, py, da, db + 1, { colour: NOVEL_COLOUR, width: 4, alpha: 0.8 });
    else view.halo(track.tl.xs[a], track.tl.ys[a], 4 / view.scale, null, NOVEL_COLOUR, { alpha: 0.6 });
  }
  const n = track.points.length;
  view.spot(track.tl.xs[0], track.tl.ys[0], '#16a34a', 'start');
  view.spot(track.tl.xs[n - 1], track.tl.ys[n - 1], '#dc2626', 'end');
  drawAlertMarks();
  const subject = subjectById(track.subjectId);
  const onFloor = picker.onFloor(s.point.z);
  view.halo(s.x, s.y, s.sigma, s.point.cov, colour, { alpha: onFloor ? 0.16 : 0.06 });
  const name = subject ? subject.name : `subject ${track.subjectId}`;
  view.marker(s.x, s.y, s.heading, colour, s.sigma > 0 ? `${name} ±${num(s.sigma, 2)} m` : name, {
    highlight: $.follow.checked,
    novel: !!s.point.novel,
    alpha: onFloor ? 1 : OTHER_FLOOR_ALPHA,
  });
  view.end();
}

function updateReadout() {
  if (!track || !track.points.length) {
    $.time.textContent = '';
    return;
  }
  const s = stateAt(replayT);
  const end = track.tl.T[track.tl.T.length - 1];
  const where =
    track.source === 'track'
      ? `track of job #${track.jobId}, frame ${s.point.seq}`
      : `stream ${s.point.stream_id.slice(0, 8)}…, seq ${s.point.seq}`;
  const unc = s.sigma > 0 ? ` ±${num(s.sigma, 2)} m` : '';
  const novel = s.point.novel ? ` · novel (${num(s.point.novelty, 2)})` : '';
  $.time.textContent =
    `t = ${num(s.t, 2)} s · x ${num(s.x, 2)} m, y ${num(s.y, 2)} m${unc}${novel} · ` +
    `replay ${duration(replayT)} / ${duration(end)} · ${where}`;
  if (document.activeElement !== $.slider) $.slider.value = String(replayT);
}

function tick(now) {
  drawQueued = false;
  if (!active) return;
  if (playing && track && track.points.length) {
    const end = track.tl.T[track.tl.T.length - 1];
    const dt = Math.min(0.25, (now - lastTick) / 1000);
    lastTick = now;
    replayT = Math.min(end, replayT + dt * Number($.speed.value || 1));
    if (replayT >= end) setPlaying(false);
  }
  if (track && track.points.length && $.follow.checked) {
    const s = stateAt(replayT);
    view.centreOn(s.x, s.y);
  }
  draw();
  updateReadout();
  publish();
  if (playing) requestDraw();
}

/** What the replay shows, for the browser tests: `window.posetrack.history`. */
function publish() {
  if (!track) {
    probe.history = null;
    return;
  }
  const s = track.points.length ? stateAt(replayT) : null;
  probe.history = {
    subjectId: track.subjectId,
    source: track.source,
    jobId: track.jobId || null,
    extent: track.extent,
    points: track.points.length,
    total: track.total,
    replayT,
    playing,
    x: s ? s.x : null,
    y: s ? s.y : null,
    sigmaM: s ? s.sigma : null,
    novel: track.novelCount,
    novelIntervals: track.tl.novel.map(([a, b]) => [track.points[a].t, track.points[b].t]),
    alerts: (track.alerts || []).map((a) => ({
      id: a.id,
      kind: a.kind,
      started_t: a.started_t,
      ended_t: a.ended_t,
      replayT: a.T,
      replayEnd: a.TEnd,
    })),
    onFloor: s ? picker.onFloor(s.point.z) : null,
  };
}

/** The novel runs under the slider, placed by replay time. */
function markTimeline() {
  const spans = [];
  if (track && track.points.length > 1) {
    const T = track.tl.T;
    const end = T[T.length - 1] || 1;
    for (const [a, b] of track.tl.novel) {
      const left = (100 * T[a]) / end;
      const width = (100 * (T[b] - T[a])) / end;
      spans.push(
        el('span', {
          style: `left:${left}%;width:${width}%`,
          title: `novel: t ${num(track.points[a].t, 2)} to ${num(track.points[b].t, 2)} s`,
        }),
      );
    }
  }
  $.novel.replaceChildren(...spans);
}

/**
 * The replay time of stream time `t` of stream `streamId`, or null when that stream has no
 * loaded point within a second of it. The points of several streams may interleave (they are
 * ordered by sample time), so each stream has its own index list.
 */
function replayTimeOf(streamId, t) {
  const idx = track.streams.get(streamId);
  if (!idx || !Number.isFinite(t)) return null;
  const { ts, T } = track.tl;
  if (t < ts[idx[0]] - 1 || t > ts[idx[idx.length - 1]] + 1) return null;
  let lo = 0;
  let hi = idx.length - 1;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (ts[idx[mid]] <= t) lo = mid;
    else hi = mid;
  }
  const k = ts[idx[hi]] <= t ? hi : lo;
  const i = idx[k];
  if (t <= ts[i] || k === idx.length - 1) return T[i];
  // Between this point and the stream's next: proportionally between their replay times.
  const j = idx[k + 1];
  const f = ts[j] > ts[i] ? Math.min(1, (t - ts[i]) / (ts[j] - ts[i])) : 0;
  return T[i] + f * (T[j] - T[i]);
}

/** The replay time of a stream's last loaded point. */
function streamEnd(streamId) {
  const idx = track.streams.get(streamId);
  return idx ? track.tl.T[idx[idx.length - 1]] : null;
}

/** Places the subject's alerts on the replay timeline (their replay times on each alert). */
function placeAlerts(list) {
  if (!track) return;
  const range = track.points.length ? track.tl.T[track.tl.T.length - 1] : 0;
  track.alerts = (list || []).map((a) => {
    const T = replayTimeOf(a.stream_id, a.started_t);
    let TEnd = a.ended_t === null ? null : replayTimeOf(a.stream_id, a.ended_t);
    // Still open, or ended after the loaded range: to the stream's last loaded point.
    if (T !== null && TEnd === null) TEnd = streamEnd(a.stream_id);
    return { ...a, T, TEnd: T === null ? null : Math.max(T, TEnd) };
  });
  const marks = [];
  for (const a of track.alerts) {
    if (a.T === null || !(range > 0)) continue;
    const left = (100 * a.T) / range;
    // A fall is a moment: a tick on top; alarms over the other kinds.
    const width = a.kind === 'fall' ? 0.5 : Math.max(0.4, (100 * (a.TEnd - a.T)) / range);
    const z = a.kind === 'fall' ? 3 : ALARM_KINDS.has(a.kind) ? 2 : 1;
    const b = el('button', {
      type: 'button',
      class: `alert-mark kind-${a.kind}`,
      style: `left:${left}%;width:${width}%;z-index:${z};background:${KIND_COLOUR[a.kind] || '#dc2626'}`,
      title: `${kindText(a)}: t ${num(a.started_t, 1)} to ${a.ended_t === null ? 'now' : `${num(a.ended_t, 1)} s`}`,
      'aria-label': `${kindText(a)} at t ${num(a.started_t, 1)} s: replay from there`,
      dataset: { alertId: a.id, kind: a.kind, startedT: a.started_t },
    });
    b.addEventListener('click', () => {
      replayT = a.T;
      lastTick = performance.now();
      requestDraw();
    });
    marks.push(b);
  }
  $.alerts.replaceChildren(...marks);
  const shown = marks.length;
  const total = track.alerts.length;
  const counts = {};
  for (const a of track.alerts) if (a.T !== null) counts[kindText(a)] = (counts[kindText(a)] || 0) + 1;
  say(
    $.alertsInfo,
    total
      ? `${shown} of the subject's ${total} alert${total === 1 ? '' : 's'} in this range` +
          (shown ? `: ${Object.entries(counts).map(([k, n]) => `${n} × ${k}`).join(', ')}` : '') +
          ' (click a mark on the timeline to replay from it)'
      : 'No alerts for this subject.',
  );
  publish();
  requestDraw();
}

async function loadAlerts(id) {
  try {
    const list = await api('/alerts', { query: { subject_id: id, limit: 1000 } });
    if (track && track.subjectId === id && track.source === 'history') placeAlerts(list);
  } catch (err) {
    say($.alertsInfo, `The alerts could not be loaded: ${err.message}`);
  }
}

function setPlaying(on) {
  playing = on && !!track && track.points.length > 1;
  $.play.textContent = playing ? 'Pause' : 'Play';
  $.play.setAttribute('aria-pressed', String(playing));
  if (playing) {
    const end = track.tl.T[track.tl.T.length - 1];
    if (replayT >= end) replayT = 0;
    lastTick = performance.now();
    requestDraw();
  }
}

/** Puts `points` ({t, x, y, heading, stream_id, seq}) on the floor plan for replay. */
function install(points, meta) {
  const tl = timeline(points);
  // Index of each point in the NaN-broken drawing arrays.
  const drawIndex = new Int32Array(points.length);
  let k = 0;
  let minX = Infinity;
  let maxX = -Infinity;
  let minY = Infinity;
  let maxY = -Infinity;
  for (let i = 0; i < points.length; i++) {
    if (i > 0 && points[i].stream_id !== points[i - 1].stream_id) k++;
    drawIndex[i] = k++;
    minX = Math.min(minX, points[i].x);
    maxX = Math.max(maxX, points[i].x);
    minY = Math.min(minY, points[i].y);
    maxY = Math.max(maxY, points[i].y);
  }
  const extent = points.length ? Math.hypot(maxX - minX, maxY - minY) : 0;
  const novelCount = points.reduce((c, p) => c + (p.novel ? 1 : 0), 0);
  // Each stream's point indices, in sample time.
  const streams = new Map();
  points.forEach((p, i) => {
    const idx = streams.get(p.stream_id);
    if (idx) idx.push(i);
    else streams.set(p.stream_id, [i]);
  });
  track = { points, tl, drawIndex, extent, novelCount, streams, alerts: [], ...meta };
  $.alerts.replaceChildren();
  say($.alertsInfo, '');
  replayT = 0;
  publish();
  const end = points.length ? tl.T[tl.T.length - 1] : 0;
  $.slider.max = String(end);
  $.slider.value = '0';
  $.slider.disabled = points.length < 2;
  $.play.disabled = points.length < 2;
  markTimeline();
  if (points.length) view.fit(minX, maxX, minY, maxY, { minSpan: 4 });
}

async function load() {
  const id = Number($.subject.value);
  if (!id) return;
  setCurrentSubject(id);
  setPlaying(false);
  say($.error, '');
  const from = $.from.value.trim();
  const to = $.to.value.trim();
  const query = { max_points: MAX_POINTS, from, to, stream_id: $.stream.value };
  $.load.disabled = true;
  say($.info, 'Loading…');
  try {
    const res = await api(`/subjects/${id}/track`, { query });
    const points = res.points || [];
    install(points, { subjectId: id, total: res.total, source: 'history' });
    fillStreams(points);
    loadAlerts(id);
    if (points.length) {
      const streams = new Set(points.map((p) => p.stream_id)).size;
      say(
        $.info,
        `${points.length} points` +
          (res.total > points.length ? ` (of ${res.total}, evenly thinned)` : '') +
          (track.tl.novel.length
            ? ` · ${track.tl.novel.length} novel interval${track.tl.novel.length === 1 ? '' : 's'}`
            : '') +
          ` · sample time ${num(points[0].t, 2)} to ${num(points[points.length - 1].t, 2)} s · ` +
          `${streams} stream${streams === 1 ? '' : 's'}`,
      );
    } else {
      say($.info, 'No estimates in this range.');
    }
  } catch (err) {
    track = null;
    say($.info, '');
    say($.error, err.message, 'error');
  } finally {
    $.load.disabled = false;
    requestDraw();
  }
}

/** A track result of a stored session (its JSON), evenly thinned to MAX_POINTS for drawing. */
function showTrackResult(result, data) {
  setPlaying(false);
  say($.error, '');
  const all = (data && data.points) || [];
  const n = all.length;
  const keep = Math.min(n, MAX_POINTS);
  const points = [];
  for (let j = 0; j < keep; j++) {
    const i = keep === 1 ? 0 : Math.round((j * (n - 1)) / (keep - 1));
    const p = all[i];
    points.push({ t: p.t, x: p.x, y: p.y, heading: p.heading, stream_id: `job-${result.job_id}`, seq: i });
  }
  install(points, { subjectId: result.subject_id, total: n, source: 'track', jobId: result.job_id });
  say(
    $.info,
    `Track of ${result.session_name} (job #${result.job_id}, model v${result.model_version}): ` +
      `${n} frames${n > points.length ? ` (${points.length} drawn)` : ''} · ${num(result.path_length_m, 2)} m ` +
      `in ${duration(result.duration_s)} · ${result.gaps} gap${result.gaps === 1 ? '' : 's'}`,
  );
  $.canvas.scrollIntoView({ block: 'nearest' });
  requestDraw();
}

function fillStreams(points) {
  const chosen = $.stream.value;
  if (chosen) return; // a filtered load: keep the list as it was
  const seen = new Map();
  for (const p of points) {
    const s = seen.get(p.stream_id);
    if (s) {
      s.n++;
      s.last = p.t;
    } else seen.set(p.stream_id, { n: 1, first: p.t, last: p.t });
  }
  const opts = [el('option', { value: '' }, 'all streams')];
  for (const [id, s] of seen) {
    opts.push(el('option', { value: id }, `${id.slice(0, 8)}… (t ${num(s.first, 1)}–${num(s.last, 1)} s)`));
  }
  $.stream.replaceChildren(...opts);
}

function init() {
  for (const [k, id] of Object.entries({
    form: 'history-form',
    subject: 'history-subject',
    from: 'history-from',
    to: 'history-to',
    stream: 'history-stream',
    load: 'history-load',
    canvas: 'history-canvas',
    slider: 'replay-slider',
    novel: 'replay-novel',
    play: 'replay-play',
    speed: 'replay-speed',
    follow: 'replay-follow',
    time: 'replay-time',
    info: 'history-info',
    error: 'history-error',
    alerts: 'replay-alerts',
    alertsInfo: 'history-alerts-info',
  })) {
    $[k] = document.getElementById(id);
  }
  view = new FloorView($.canvas, {
    onChange: requestDraw,
    onUserPan: () => {
      $.follow.checked = false;
    },
  });
  $.form.addEventListener('submit', (e) => {
    e.preventDefault();
    load();
  });
  $.subject.addEventListener('change', () => {
    $.stream.replaceChildren(el('option', { value: '' }, 'all streams'));
    load();
    refreshTracks(Number($.subject.value));
  });
  $.stream.addEventListener('change', load);
  $.play.addEventListener('click', () => setPlaying(!playing));
  $.slider.addEventListener('input', () => {
    replayT = Number($.slider.value);
    lastTick = performance.now();
    requestDraw();
  });
  $.follow.addEventListener('change', requestDraw);
  $.speed.addEventListener('change', () => {
    lastTick = performance.now();
  });
  document.getElementById('history-zoom-in').addEventListener('click', () => view.zoomAt(1.5));
  document.getElementById('history-zoom-out').addEventListener('click', () => view.zoomAt(1 / 1.5));
  onSubjects(() => {
    if (active) fillSubjectSelect($.subject, $.subject.value || undefined);
  });
  initTracks(showTrackResult);
  picker = new SitePicker({
    siteSelect: document.getElementById('history-site'),
    floorSelect: document.getElementById('history-floor'),
    legend: document.getElementById('history-floor-legend'),
    box: document.getElementById('history-site-bar'),
    onChange: (why) => {
      if (why === 'site') fitPlan = true;
      requestDraw();
      publish();
    },
  });
  picker.fill();
  initialised = true;
}

export async function enter() {
  if (!initialised) init();
  const first = !active && !track;
  active = true;
  requestDraw();
  loadSites(true).then(() => requestDraw(), () => {});
  try {
    await loadSubjects();
  } catch {
    return;
  }
  fillSubjectSelect($.subject, track ? track.subjectId : undefined);
  if (first && $.subject.value) load();
  if ($.subject.value) refreshTracks(Number($.subject.value));
}

export function leave() {
  active = false;
  setPlaying(false);
  cancelAnimationFrame(rafId);
  drawQueued = false;
}
