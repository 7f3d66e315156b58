// The live view (#/live): the operator WebSocket feeds the latest estimate of every subject; the
// floor plan is drawn once per animation frame (never once per message) with a fading trail and a
// heading arrow per subject, and around each dot its uncertainty halo (the estimate's covariance,
// radial RMS sigma_m; the dot outlined in orange while the estimate is novel); the side list shows
// state, speed, sigma and model, and follows a subject on click. The socket reconnects with
// backoff while the view is open.
//
// Issue 13: the socket's `snapshot` carries the open alerts and `alert` messages change them
// (alerts.js keeps them and draws the panel); a subject with an unacknowledged alarm gets a
// pulsing red ring. Positions carry the posture: a badge in the list, and the detail panel
// (the followed subject, else the first with a posture) draws its stick figure. A site's plan
// goes under the grid, its zones over it (highlighted while someone is inside), and with a
// floor chosen the subjects on other floors are faded; admins and analysts draw zones.

import { api, wsUrl, getToken, tokenRole, canEditSites } from './api.js';
import { FloorView, Trail } from './floor.js';
import { el, num, clock, subjectColour } from './util.js';
import { loadSubjects, cachedSubjects, subjectById, onSubjects } from './subjects.js';
import { probe } from './probe.js';
import * as alerts from './alerts.js';
import { postureBadge, setPostureBadge, createFigure, updateFigure } from './posture.js';
import { SitePicker, loadSites, onSites } from './plans.js';
import { ZoneEditor } from './zones.js';

const IDLE_MS = 2000; // no estimate for longer than this: idle
const LATENCY_KEEP = 2000; // latencies kept for the percentiles
const FPS_WINDOW_MS = 2000;
const SPEED_WINDOW_S = 1.0; // speed over the last second of sample time
const LIST_EVERY_MS = 250; // the side list's text is refreshed at 4 Hz
const PULSE_MS = 1200; // the alarm ring's pulse
const OTHER_FLOOR_ALPHA = 0.22;

const stats = probe.stats;
const markers = probe.markers;

let initialised = false;
let active = false;
let view = null;
let canvas = null;
let listNode = null;
let statusNode = null;
let statsNode = null;
let countNode = null;
let followNode = null;
let picker = null;
let zones = null;
let detail = null; // {box, name, badge, figure, where}
let fitPlan = false; // fit the view to the plan once it has loaded

/** id -> the subject's live state (latest estimate, trail, recent points for the speed). */
const tracks = new Map();
let following = null;
let fitted = false;
let dirty = true;
let listStale = true;
let rafId = 0;

let ws = null;
let attempt = 0;
let retryTimer = 0;
let lagged = 0;
let missed = 0;

// Arrival times (performance.now()) of messages not yet drawn, and the latencies measured.
let pending = [];
const latencies = new Float64Array(LATENCY_KEEP);
let latencyCount = 0;
let latencyNext = 0;
const frameTimes = [];
let lastList = 0;
let lastPercentiles = 0;
let rateMark = { t: performance.now(), messages: 0, rate: 0 };
let subjectsAsked = 0;

function trackFor(id) {
  let tr = tracks.get(id);
  if (!tr) {
    tr = {
      id,
      x: 0,
      y: 0,
      z: 0,
      heading: 0,
      t: 0,
      seq: null,
      stream: null,
      model: null,
      cluster: null,
      gap: false,
      sigma: 0,
      cov: null,
      novelty: 0,
      novel: false,
      posture: null,
      lastWall: 0,
      streamed: false,
      trail: new Trail({ maxPoints: 900, minStep: 0.03, minDt: 0.25 }),
      recent: [],
      changed: true,
      colour: subjectColour(id),
    };
    tracks.set(id, tr);
    listStale = true;
    if (!subjectById(id) && performance.now() - subjectsAsked > 5000) {
      subjectsAsked = performance.now();
      loadSubjects(true).catch(() => {});
    }
  }
  return tr;
}

/** Applies one estimate (or snapshot position) to its subject. */
function apply(p, fromSnapshot) {
  const id = Number(p.subject_id);
  const tr = trackFor(id);
  if (tr.stream === p.stream_id && tr.seq !== null && p.seq <= tr.seq) return; // already have it
  if (tr.stream !== null && tr.stream !== p.stream_id) {
    tr.trail.break();
    tr.recent.length = 0;
  }
  tr.x = p.x;
  tr.y = p.y;
  tr.z = p.z;
  tr.heading = p.heading;
  tr.t = p.t;
  tr.seq = p.seq;
  tr.stream = p.stream_id;
  tr.model = p.model_version;
  tr.cluster = p.cluster;
  tr.gap = !!p.gap;
  tr.sigma = Number(p.sigma_m) || 0;
  tr.cov = Array.isArray(p.cov) ? p.cov : null;
  tr.novelty = Number(p.novelty) || 0;
  tr.novel = !!p.novel;
  tr.posture = p.posture || null;
  tr.changed = true;
  if (fromSnapshot) {
    tr.lastWall = tr.lastWall || Date.now();
  } else {
    tr.lastWall = Date.now();
    tr.streamed = true;
  }
  tr.trail.add(p.x, p.y, p.t);
  const r = tr.recent;
  r.push(p.t, p.x, p.y);
  while (r.length > 6 && r[0] < p.t - SPEED_WINDOW_S) r.splice(0, 3);

  const m = markers[id] || (markers[id] = {});
  m.x = p.x;
  m.y = p.y;
  m.z = p.z;
  m.heading = p.heading;
  m.t = p.t;
  m.seq = p.seq;
  m.sigma_m = tr.sigma;
  m.cov = tr.cov;
  m.novelty = tr.novelty;
  m.novel = tr.novel;
  m.posture = tr.posture ? tr.posture.posture : null;
}

/** The label on the map: the name, and the expected error once there is one. */
function labelOf(tr) {
  return tr.sigma > 0 ? `${nameOf(tr.id)} ±${sigmaText(tr.sigma)}` : nameOf(tr.id);
}

function sigmaText(sigma) {
  return sigma < 1 ? `${Math.round(sigma * 100)} cm` : `${num(sigma, sigma < 10 ? 2 : 1)} m`;
}

function speedOf(tr) {
  const r = tr.recent;
  const n = r.length;
  if (n < 6) return null;
  const dt = r[n - 3] - r[0];
  if (!(dt > 0)) return null;
  return Math.hypot(r[n - 2] - r[1], r[n - 1] - r[2]) / dt;
}

function onMessage(ev) {
  const arrived = performance.now();
  stats.messages++;
  let m;
  try {
    m = JSON.parse(ev.data);
  } catch {
    return;
  }
  switch (m.type) {
    case 'estimate':
      apply(m, false);
      break;
    case 'snapshot':
      for (const p of m.positions || []) apply(p, true);
      // The open alerts, sent again after a lag: they replace what we had.
      if (Array.isArray(m.alerts)) alerts.replaceOpen(m.alerts);
      break;
    case 'alert':
      alerts.applyEvent(m.event, m.alert);
      break;
    case 'lagged':
      // The service skipped `missed` estimates; the newest of each subject follows.
      lagged++;
      missed += Number(m.missed) || 0;
      stats.lagged = lagged;
      stats.missed = missed;
      break;
    case 'error':
      console.warn('live socket:', m.message);
      break;
    default:
      break;
  }
  if (pending.length < 20000) pending.push(arrived);
  dirty = true;
}

function setStatus(text, kind = '') {
  if (!statusNode) return;
  statusNode.textContent = text;
  statusNode.dataset.kind = kind;
}

function connect() {
  clearTimeout(retryTimer);
  if (!active || !getToken() || ws) return;
  setStatus(attempt ? 'reconnecting…' : 'connecting…', 'warn');
  const sock = new WebSocket(wsUrl('/ws/live'));
  ws = sock;
  let opened = false;
  sock.onopen = () => {
    opened = true;
    attempt = 0;
    alerts.attachFeed(true);
    for (const tr of tracks.values()) tr.trail.break();
    setStatus('live', 'ok');
  };
  sock.onmessage = onMessage;
  sock.onerror = () => {};
  sock.onclose = (ev) => {
    if (ws !== sock) return;
    ws = null;
    alerts.attachFeed(false);
    if (!active) return;
    if (!opened) {
      // The upgrade was refused: a 401 or 403 shows the sign-in or the permission message.
      api('/subjects').catch(() => {});
    }
    const delay = Math.min(10000, 500 * 2 ** Math.min(attempt, 5)) * (0.8 + 0.4 * Math.random());
    attempt++;
    const why = ev.code === 1001 ? 'the service is stopping' : `closed${ev.code ? ` (${ev.code})` : ''}`;
    setStatus(`disconnected: ${why}; retrying in ${(delay / 1000).toFixed(1)} s`, 'warn');
    retryTimer = setTimeout(connect, delay);
  };
}

function disconnect() {
  clearTimeout(retryTimer);
  alerts.attachFeed(false);
  if (ws) {
    const sock = ws;
    ws = null;
    sock.onclose = null;
    sock.onmessage = null;
    sock.close(1000);
  }
}

function nameOf(id) {
  const s = subjectById(id);
  return s ? s.name : `subject ${id}`;
}

function isIdle(tr, now) {
  return now - tr.lastWall > IDLE_MS || !tr.streamed;
}

function fitAll() {
  if (!tracks.size) return;
  let minX = Infinity;
  let maxX = -Infinity;
  let minY = Infinity;
  let maxY = -Infinity;
  for (const tr of tracks.values()) {
    minX = Math.min(minX, tr.x);
    maxX = Math.max(maxX, tr.x);
    minY = Math.min(minY, tr.y);
    maxY = Math.max(maxY, tr.y);
  }
  view.fit(minX, maxX, minY, maxY, { minSpan: 8 });
  fitted = true;
}

function follow(id) {
  following = following === id ? null : id;
  const tr = following !== null ? tracks.get(following) : null;
  if (tr) view.centreOn(tr.x, tr.y);
  listStale = true;
  dirty = true;
  updateFollowNote();
}

function updateFollowNote() {
  if (!followNode) return;
  followNode.hidden = following === null;
  if (following !== null) followNode.querySelector('.who').textContent = nameOf(following);
}

function buildList() {
  const ids = new Set(cachedSubjects().map((s) => s.id));
  for (const id of tracks.keys()) ids.add(id);
  const sorted = [...ids].sort((a, b) => a - b);
  const items = sorted.map((id) => {
    const li = el(
      'li',
      { dataset: { subjectId: id }, tabindex: 0, title: 'Click to follow' },
      el('span', { class: 'swatch', style: `background:${subjectColour(id)}` }),
      el(
        'div',
        { class: 'subject-main' },
        el('div', { class: 'subject-name' }, nameOf(id), el('span', { class: 'muted' }, ` #${id}`)),
        el('div', { class: 'subject-state' }),
        postureBadge(null, { small: true }),
      ),
      el(
        'div',
        { class: 'subject-side' },
        el('div', { class: 'subject-speed' }),
        el('div', { class: 'subject-sigma', title: 'Expected horizontal error (radial RMS), from the model' }),
        el('div', { class: 'subject-model muted' }),
      ),
    );
    li.addEventListener('click', () => follow(id));
    li.addEventListener('keydown', (e) => {
      if (e.key === 'Enter' || e.key === ' ') {
        e.preventDefault();
        follow(id);
      }
    });
    const tr = tracks.get(id);
    if (tr) tr.changed = true;
    return li;
  });
  if (!items.length) items.push(el('li', { class: 'empty' }, 'No subjects yet.'));
  listNode.replaceChildren(...items);
  listStale = false;
  lastList = 0;
}

function setText(node, text) {
  if (node.textContent !== text) node.textContent = text;
}

function updateListText(now) {
  let streaming = 0;
  const alarmed = alerts.alarmSubjects();
  for (const li of listNode.children) {
    const id = Number(li.dataset.subjectId);
    if (!id) continue;
    const tr = tracks.get(id);
    const state = li.querySelector('.subject-state');
    const speed = li.querySelector('.subject-speed');
    const model = li.querySelector('.subject-model');
    const sigma = li.querySelector('.subject-sigma');
    const s = subjectById(id);
    li.classList.toggle('following', following === id);
    if (!tr) {
      setText(state, 'no position yet');
      setText(speed, '');
      const v = s && s.active_model_version;
      setText(model, v ? `model v${v}` : 'no model');
      setText(sigma, '');
      li.classList.remove('streaming', 'novel');
      li.classList.add('idle');
      continue;
    }
    const idle = isIdle(tr, now);
    if (!idle) streaming++;
    li.classList.toggle('streaming', !idle);
    li.classList.toggle('idle', idle);
    // A position known only from the snapshot: its stream was already quiet when we connected.
    const idleText = tr.streamed ? `idle since ${clock(tr.lastWall)}` : `idle since before ${clock(tr.lastWall)}`;
    setText(state, idle ? idleText : tr.gap ? 'streaming (gap)' : 'streaming');
    const v = idle ? null : speedOf(tr);
    setText(speed, v === null ? '—' : `${num(v, 2)} m/s`);
    setText(model, tr.model ? `model v${tr.model}` : '');
    setText(sigma, tr.sigma > 0 ? `±${sigmaText(tr.sigma)}` : '');
    setPostureBadge(li.querySelector('.posture-badge'), tr.posture, { stale: idle });
    li.classList.toggle('alarm', alarmed.has(id));
    // Novel: the posture change is unlike the model's training (a tooltip says how unlike).
    li.classList.toggle('novel', tr.novel);
    const tip = tr.novel
      ? `Novel posture change (novelty ${num(tr.novelty, 2)}): less trustworthy than ±${sigmaText(tr.sigma)} says`
      : 'Click to follow';
    if (li.title !== tip) li.title = tip;
  }
  if (countNode) {
    setText(countNode, `${streaming} streaming · ${tracks.size} with positions`);
  }
}

function percentiles() {
  const n = latencyCount;
  if (!n) return;
  const sorted = Array.from(latencies.subarray(0, n)).sort((a, b) => a - b);
  const at = (q) => sorted[Math.min(n - 1, Math.max(0, Math.ceil(q * n) - 1))];
  stats.latencyP50Ms = at(0.5);
  stats.latencyP95Ms = at(0.95);
}

/** The plan of the chosen site under the grid; says on the canvas whether it was drawn. */
function preparePlan() {
  const entry = picker.planEntry();
  view.setPlan(entry.state === 'ready' ? entry.plan : null);
  if (fitPlan && entry.state !== 'loading') {
    fitPlan = false;
    const b = view.planBounds();
    if (b) {
      view.fit(b.minX, b.maxX, b.minY, b.maxY, { margin: 0.04, minSpan: 4 });
      fitted = true;
    }
  }
  return entry;
}

function drawMarkers(wall) {
  const alarmed = alerts.alarmSubjects();
  const phase = ((performance.now() % PULSE_MS) / PULSE_MS) || 0.001;
  const drawn = [];
  const one = (tr, highlight) => {
    const onFloor = picker.onFloor(tr.z);
    const idle = isIdle(tr, wall);
    const alpha = onFloor ? (idle ? 0.55 : 1) : OTHER_FLOOR_ALPHA;
    const alarm = alarmed.has(tr.id);
    view.marker(tr.x, tr.y, tr.heading, tr.colour, labelOf(tr), {
      alpha,
      highlight,
      novel: tr.novel,
      alarm: alarm ? phase : 0,
    });
    drawn.push({ id: tr.id, x: tr.x, y: tr.y, z: tr.z, floor: picker.floorName(tr.z) || null, onFloor, alpha, alarm });
  };
  for (const tr of tracks.values()) if (tr.id !== following) one(tr, false);
  const f = following !== null ? tracks.get(following) : null;
  if (f) one(f, true);
  probe.drawnSubjects = drawn;
  return alarmed.size > 0;
}

function draw() {
  const entry = preparePlan();
  if (!view.begin()) return false;
  canvas.dataset.plan = entry.state === 'ready' ? (view.planDrawn ? 'drawn' : 'off-screen') : entry.state;
  const wall = Date.now();
  const shownZones = picker.zones();
  const drawnZones = view.zones(shownZones, { highlight: alerts.occupiedZones(), selected: zones.selected });
  canvas.dataset.zones = drawnZones.join(',');
  for (const tr of tracks.values()) {
    if (picker.onFloor(tr.z)) view.trail(tr.trail, tr.colour, { headX: tr.x, headY: tr.y });
  }
  // Halos under every marker; what was drawn goes to the probe (for the browser tests).
  for (const tr of tracks.values()) {
    const faded = isIdle(tr, wall) || !picker.onFloor(tr.z);
    const h = view.halo(tr.x, tr.y, tr.sigma, tr.cov, tr.colour, { alpha: faded ? 0.08 : 0.16 });
    const m = markers[tr.id];
    if (m) m.halo = h ? { seq: tr.seq, sigma_m: tr.sigma, scale: view.scale, ...h } : { seq: tr.seq, sigma_m: tr.sigma, scale: view.scale, rPx: 0 };
  }
  const pulsing = drawMarkers(wall);
  zones.drawDraft();
  if (!tracks.size) view.note('No positions yet: they appear here as soon as a gateway streams.');
  else if (entry.state === 'error') view.note(`The site plan could not be shown: ${entry.error}`);
  view.end();
  // Full-precision positions on the list items.
  for (const tr of tracks.values()) {
    if (!tr.changed) continue;
    tr.changed = false;
    const li = listNode.querySelector(`li[data-subject-id="${tr.id}"]`);
    if (li) {
      li.dataset.x = String(tr.x);
      li.dataset.y = String(tr.y);
    } else {
      listStale = true;
      tr.changed = true;
    }
  }
  // The alarm ring pulses: keep drawing while one is shown.
  if (pulsing) dirty = true;
  return true;
}

/** The subject the detail panel shows: the followed one, else the first with a posture. */
function detailSubject() {
  if (following !== null && tracks.has(following)) return tracks.get(following);
  let best = null;
  for (const tr of tracks.values()) {
    if (tr.posture && (!best || tr.id < best.id)) best = tr;
  }
  return best;
}

function updateDetail(now) {
  const tr = detailSubject();
  detail.box.hidden = !tr;
  if (!tr) return;
  const stale = isIdle(tr, now);
  setText(detail.name, nameOf(tr.id));
  detail.box.dataset.subjectId = String(tr.id);
  setPostureBadge(detail.badge, tr.posture, { stale });
  updateFigure(detail.figure, tr.posture, { stale });
  const floor = picker.floorName(tr.z);
  const since = tr.posture ? ` · since t ${num(tr.posture.since, 1)} s` : ' · no posture (the model lacks pelvis and leg devices)';
  setText(detail.where, `x ${num(tr.x, 2)}, y ${num(tr.y, 2)}, z ${num(tr.z, 2)} m${floor ? ` (${floor})` : ''}${since}`);
}

function frame() {
  rafId = requestAnimationFrame(frame);
  const start = performance.now();
  if (listStale) buildList();
  if (following !== null) {
    const tr = tracks.get(following);
    if (tr) view.centreOn(tr.x, tr.y);
  }
  if (!fitted && tracks.size && following === null) fitAll();
  let drew = false;
  if (dirty || view.dirty) {
    const t0 = performance.now();
    drew = draw();
    dirty = false;
    // Time spent drawing one frame (a moving average), for diagnosis.
    stats.drawMs = stats.drawMs === undefined ? performance.now() - t0 : 0.9 * stats.drawMs + 0.1 * (performance.now() - t0);
  }
  if (start - lastList >= LIST_EVERY_MS) {
    lastList = start;
    updateListText(Date.now());
    updateDetail(Date.now());
  }
  const end = performance.now();
  if (drew) {
    for (const a of pending) {
      latencies[latencyNext] = end - a;
      latencyNext = (latencyNext + 1) % LATENCY_KEEP;
      if (latencyCount < LATENCY_KEEP) latencyCount++;
    }
    pending = [];
    stats.frames++;
    frameTimes.push(end);
  }
  while (frameTimes.length && frameTimes[0] < end - FPS_WINDOW_MS) frameTimes.shift();
  stats.fps = frameTimes.length / (FPS_WINDOW_MS / 1000);
  if (end - lastPercentiles >= 250) {
    lastPercentiles = end;
    percentiles();
    const dt = (end - rateMark.t) / 1000;
    if (dt >= 1) {
      rateMark = { t: end, messages: stats.messages, rate: (stats.messages - rateMark.messages) / dt };
    }
    stats.messagesPerSecond = rateMark.rate;
    if (statsNode) {
      const p50 = stats.latencyP50Ms === null ? '—' : num(stats.latencyP50Ms, 1);
      const p95 = stats.latencyP95Ms === null ? '—' : num(stats.latencyP95Ms, 1);
      setText(
        statsNode,
        `${Math.round(stats.fps)} fps · latency p50 ${p50} ms, p95 ${p95} ms · ${Math.round(rateMark.rate)} msg/s` +
          (missed ? ` · ${missed} skipped` : ''),
      );
    }
  }
}

function initSites() {
  picker = new SitePicker({
    siteSelect: document.getElementById('live-site'),
    floorSelect: document.getElementById('live-floor'),
    legend: document.getElementById('live-floor-legend'),
    box: document.getElementById('live-site-bar'),
    onChange: (why) => {
      if (why === 'site') fitPlan = true;
      if (why !== 'plan') zones.refresh();
      dirty = true;
    },
  });
  zones = new ZoneEditor({
    picker,
    view,
    onChange: () => {
      dirty = true;
    },
  });
  let first = true;
  onSites(() => {
    // The first list: fit the view to the chosen site's plan once it has loaded.
    if (first) fitPlan = true;
    first = false;
    zones.refresh();
    dirty = true;
  });
  document.getElementById('zone-draw').addEventListener('click', () => {
    // The map must stay put under the clicks.
    if (following !== null) follow(following);
  });
  picker.fill();
}

function initDetail() {
  const figure = createFigure();
  document.getElementById('detail-figure').replaceWith(figure);
  figure.id = 'detail-figure';
  detail = {
    box: document.getElementById('subject-detail'),
    name: document.getElementById('detail-name'),
    badge: document.getElementById('detail-posture'),
    figure,
    where: document.getElementById('detail-where'),
  };
}

function init() {
  canvas = document.getElementById('floor');
  listNode = document.getElementById('subject-list');
  statusNode = document.getElementById('live-status');
  statsNode = document.getElementById('live-stats');
  countNode = document.getElementById('live-count');
  followNode = document.getElementById('live-following');
  view = new FloorView(canvas, {
    onChange: () => {
      dirty = true;
    },
    onUserPan: () => {
      if (following !== null) follow(following);
    },
    onTap: (x, y) => zones.tap(x, y),
    onHover: (x, y) => zones.move(x, y),
  });
  initSites();
  initDetail();
  alerts.onAlerts(() => {
    dirty = true;
  });
  alerts.onFollow((id) => {
    if (following !== id) follow(id);
  });
  document.getElementById('live-fit').addEventListener('click', () => {
    if (following !== null) follow(following);
    fitAll();
  });
  document.getElementById('live-zoom-in').addEventListener('click', () => view.zoomAt(1.5));
  document.getElementById('live-zoom-out').addEventListener('click', () => view.zoomAt(1 / 1.5));
  document.getElementById('live-unfollow').addEventListener('click', () => {
    if (following !== null) follow(following);
  });
  onSubjects(() => {
    listStale = true;
  });
  initialised = true;
}

export function enter() {
  if (!initialised) init();
  if (active) return;
  active = true;
  dirty = true;
  listStale = true;
  loadSubjects().catch(() => {});
  loadSites(true).catch(() => {});
  tokenRole().then((role) => zones.setCanWrite(canEditSites(role)), () => zones.setCanWrite(false));
  updateFollowNote();
  connect();
  cancelAnimationFrame(rafId);
  rafId = requestAnimationFrame(frame);
}

export function leave() {
  active = false;
  disconnect();
  cancelAnimationFrame(rafId);
  pending = [];
  setStatus('paused', '');
}
