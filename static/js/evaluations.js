// Evaluations (#/evaluations, #/evaluations/ID): run a model version against double integration
// on sessions with ground truth, list past evaluations, and show one: the metrics per session and,
// for a chosen session, the cumulative translation error over time (the paper's figures 6 and 8)
// and the true, manifold and double-integration trajectories on the plane (figures 7 and 11),
// drawn with uPlot (vendored in /vendor/uplot/).

import { api } from './api.js';
import { el, num, dateTime, duration, say } from './util.js';
import {
  loadSubjects,
  fillSubjectSelect,
  setCurrentSubject,
  onSubjects,
  subjectById,
} from './subjects.js';
import { probe } from './probe.js';

const MAX_POINTS = 1000;
const COLOURS = {
  truth: '#111827',
  manifold: '#2563eb',
  double_integration: '#ea580c',
};

let initialised = false;
let active = false;
const $ = {};
const cache = new Map(); // evaluation id -> evaluation
let shown = null; // the evaluation on screen
let plots = { error: null, trajectory: null };
let formSeq = 0;
let resizeObserver = null;
let resizeQueued = false;

// ---------------------------------------------------------------------------------------------
// The form and the list

async function refreshForm() {
  const id = Number($.subject.value);
  const seq = ++formSeq;
  say($.formError, '');
  if (!id) {
    $.version.replaceChildren();
    $.sessions.replaceChildren();
    $.list.replaceChildren();
    return;
  }
  try {
    const [models, sessions, evaluations] = await Promise.all([
      api(`/subjects/${id}/models`),
      api(`/subjects/${id}/sessions`),
      api(`/subjects/${id}/evaluations`),
    ]);
    if (seq !== formSeq) return;
    fillVersions(models || []);
    fillSessions(sessions || []);
    fillList(evaluations || [], sessions || []);
  } catch (err) {
    if (seq !== formSeq) return;
    say($.formError, err.message, 'error');
  }
}

function fillVersions(models) {
  const opts = models
    .slice()
    .reverse()
    .map((m) => el('option', { value: m.version }, `v${m.version}${m.active ? ' (active)' : ''} · ${m.params?.features ?? ''}`));
  if (!opts.length) opts.push(el('option', { value: '' }, 'no models: train one first'));
  $.version.replaceChildren(...opts);
  const act = models.find((m) => m.active);
  if (act) $.version.value = String(act.version);
  $.version.disabled = !models.length;
}

function fillSessions(sessions) {
  const withTruth = sessions.filter((s) => s.has_ground_truth);
  const items = withTruth.map((s) =>
    el(
      'label',
      { class: 'check' },
      el('input', { type: 'checkbox', name: 'evaluation-session', value: s.id }),
      ` ${s.name} `,
      el(
        'span',
        { class: 'muted' },
        `#${s.id} · ${num(s.duration_s, 1)} s · ${num(s.distance_m, 1)} m`,
      ),
    ),
  );
  if (!items.length) items.push(el('p', { class: 'muted' }, 'No sessions with ground truth.'));
  $.sessions.replaceChildren(...items);
}

function fillList(evaluations, sessions) {
  const names = new Map(sessions.map((s) => [s.id, s.name]));
  const items = evaluations
    .slice()
    .reverse()
    .map((e) => {
      const m = e.summary?.manifold || {};
      const d = e.summary?.double_integration || {};
      const trials = e.summary?.trials ?? e.session_ids.length;
      return el(
        'li',
        { dataset: { evaluationId: e.id }, class: shown && shown.id === e.id ? 'current' : null },
        el(
          'a',
          { href: `#/evaluations/${e.id}` },
          el('strong', {}, `#${e.id}`),
          ` · model v${e.model_version} · `,
          e.session_ids.map((id) => names.get(id) || `#${id}`).join(', '),
        ),
        el(
          'div',
          { class: 'muted' },
          `${dateTime(e.created_at)} · ${trials} session${trials === 1 ? '' : 's'} · median PDE ` +
            `${num(m.median_pde_percent, 1)} % vs ${num(d.median_pde_percent, 1)} %`,
        ),
      );
    });
  if (!items.length) items.push(el('li', { class: 'empty' }, 'No evaluations yet.'));
  $.list.replaceChildren(...items);
}

async function submit(e) {
  e.preventDefault();
  const subject = Number($.subject.value);
  const ids = [...$.sessions.querySelectorAll('input:checked')].map((i) => Number(i.value));
  say($.formError, '');
  if (!subject) return;
  if (!ids.length) {
    say($.formError, 'Choose at least one session with ground truth.', 'error');
    return;
  }
  const body = { subject_id: subject, session_ids: ids, max_points: MAX_POINTS };
  if ($.version.value) body.model_version = Number($.version.value);
  $.submit.disabled = true;
  say($.running, 'Evaluating…');
  try {
    const ev = await api('/evaluations', { method: 'POST', json: body });
    cache.set(ev.id, ev);
    say($.running, '');
    location.hash = `#/evaluations/${ev.id}`;
    refreshForm(); // the new evaluation joins the list
  } catch (err) {
    say($.running, '');
    const field = err.details && err.details.field ? ` (${err.details.field})` : '';
    say($.formError, `${err.message}${field}`, 'error');
  } finally {
    $.submit.disabled = false;
  }
}

// ---------------------------------------------------------------------------------------------
// One evaluation

async function open(id) {
  say($.resultError, '');
  let ev = cache.get(id);
  if (!ev) {
    say($.running, `Loading evaluation #${id}…`);
    try {
      ev = await api(`/evaluations/${id}`);
      cache.set(id, ev);
    } catch (err) {
      say($.running, '');
      $.result.hidden = true;
      say($.resultError, `Evaluation #${id}: ${err.message}`, 'error');
      return;
    }
    say($.running, '');
  }
  if (Number($.subject.value) !== ev.subject_id) {
    setCurrentSubject(ev.subject_id);
    fillSubjectSelect($.subject, ev.subject_id);
    refreshForm();
  } else {
    for (const li of $.list.children) li.classList.toggle('current', Number(li.dataset.evaluationId) === ev.id);
  }
  const fresh = !shown || shown.id !== ev.id;
  render(ev);
  if (fresh) $.result.scrollIntoView({ block: 'start' });
}

function better(a, b) {
  if (typeof a !== 'number' || typeof b !== 'number') return [null, null];
  if (a < b) return ['better', null];
  if (b < a) return [null, 'better'];
  return [null, null];
}

const METRICS = [
  ['final_error_m', 3],
  ['pde_percent', 1],
  ['ate_m', 3],
  ['cumulative_error_m', 2],
];

function metricCells(m, d) {
  const cells = [];
  const pairs = METRICS.map(([k, digits]) => [num(m[k], digits), num(d[k], digits), better(m[k], d[k])]);
  for (const [mv, , [bm]] of pairs) cells.push(el('td', { class: `num ${bm || ''}` }, mv));
  for (const [, dv, [, bd]] of pairs) cells.push(el('td', { class: `num ${bd || ''}` }, dv));
  return cells;
}

function render(ev) {
  shown = ev;
  const result = ev.result || {};
  const sessions = result.sessions || [];
  const subject = subjectById(ev.subject_id);
  $.result.hidden = false;
  $.title.textContent =
    `Evaluation #${ev.id} · ${subject ? subject.name : `subject ${ev.subject_id}`} · model v${ev.model_version}`;
  $.meta.textContent = `${dateTime(ev.created_at)} · ${sessions.length} session${sessions.length === 1 ? '' : 's'} · up to ${ev.max_points} points per curve`;

  // Summary cards.
  const s = result.summary || {};
  const sm = s.manifold || {};
  const sd = s.double_integration || {};
  const card = (title, value, sub) =>
    el('div', { class: 'card' }, el('div', { class: 'card-title' }, title), el('div', { class: 'card-value' }, value), el('div', { class: 'card-sub muted' }, sub));
  $.summary.replaceChildren(
    card('Median PDE', `${num(sm.median_pde_percent, 1)} %`, `double integration ${num(sd.median_pde_percent, 1)} %`),
    card('Median final error', `${num(sm.median_final_error_m, 3)} m`, `double integration ${num(sd.median_final_error_m, 3)} m`),
    card('Median ATE', `${num(sm.median_ate_m, 3)} m`, `double integration ${num(sd.median_ate_m, 3)} m`),
    card(
      'Manifold wins',
      `${s.manifold_wins_final_error ?? '—'} / ${s.trials ?? sessions.length}`,
      `on final error; ${s.manifold_wins_cumulative_error ?? '—'} on cumulative error`,
    ),
  );

  // The table.
  const rows = sessions.map((r) => {
    const tr = el(
      'tr',
      { dataset: { sessionId: r.session_id }, tabindex: 0, title: 'Show this session in the plots' },
      el('td', {}, el('span', { class: 'muted' }, `#${r.session_id} `), r.trial),
      el('td', { class: 'num' }, duration(r.duration_s)),
      el('td', { class: 'num' }, num(r.distance_m, 2)),
      ...metricCells(r.manifold || {}, r.double_integration || {}),
    );
    tr.addEventListener('click', () => choose(r.session_id));
    return tr;
  });
  $.tbody.replaceChildren(...rows);
  const medians = {};
  const mediansD = {};
  for (const [k] of METRICS) {
    medians[k] = sm[`median_${k}`];
    mediansD[k] = sd[`median_${k}`];
  }
  $.tfoot.replaceChildren(
    el(
      'tr',
      {},
      el('td', { colspan: 3 }, 'Median'),
      ...metricCells(medians, mediansD),
    ),
  );

  // The session for the plots.
  $.session.replaceChildren(
    ...sessions.map((r) => el('option', { value: r.session_id }, `${r.trial} (#${r.session_id})`)),
  );
  if (sessions.length) choose(sessions[0].session_id);
  else destroyPlots();
}

function choose(sessionId) {
  $.session.value = String(sessionId);
  for (const tr of $.tbody.children) tr.classList.toggle('chosen', Number(tr.dataset.sessionId) === sessionId);
  const r = (shown?.result?.sessions || []).find((x) => x.session_id === sessionId);
  if (r) drawPlots(r);
}

// ---------------------------------------------------------------------------------------------
// Plots

function destroyPlots() {
  for (const k of Object.keys(plots)) {
    if (plots[k]) plots[k].destroy();
    plots[k] = null;
  }
  delete probe.plots.error;
  delete probe.plots.trajectory;
}

function record(name, u) {
  const series = u.series.slice(1).filter((s) => s.show).length;
  const points = u.mode === 2 ? (u.data[1] ? u.data[1][0].length : 0) : u.data[0].length;
  const entry = { series, points, session_id: Number($.session.value) };
  Object.defineProperty(entry, 'instance', { value: u, enumerable: false });
  probe.plots[name] = entry;
}

/** A uPlot path builder for x-y data (mode 2): one polyline in data order. */
function xyPaths(u, seriesIdx) {
  const [xs, ys] = u.data[seriesIdx];
  const s = u.series[seriesIdx];
  const xk = s.facets[0].scale;
  const yk = s.facets[1].scale;
  const stroke = new Path2D();
  let pen = false;
  for (let i = 0; i < xs.length; i++) {
    const x = xs[i];
    const y = ys[i];
    if (x === null || y === null || !Number.isFinite(x) || !Number.isFinite(y)) {
      pen = false;
      continue;
    }
    const px = u.valToPos(x, xk, true);
    const py = u.valToPos(y, yk, true);
    if (pen) stroke.lineTo(px, py);
    else stroke.moveTo(px, py);
    pen = true;
  }
  return { stroke, fill: null, clip: null, band: null, gaps: null, flags: 0 };
}

function extent(xs, ys) {
  let minX = Infinity;
  let maxX = -Infinity;
  let minY = Infinity;
  let maxY = -Infinity;
  for (let i = 0; i < xs.length; i++) {
    if (!Number.isFinite(xs[i]) || !Number.isFinite(ys[i])) continue;
    minX = Math.min(minX, xs[i]);
    maxX = Math.max(maxX, xs[i]);
    minY = Math.min(minY, ys[i]);
    maxY = Math.max(maxY, ys[i]);
  }
  return { minX, maxX, minY, maxY };
}

/** Equal metres per pixel on both axes over the shown series. */
function equalAspect(u, extents) {
  let minX = Infinity;
  let maxX = -Infinity;
  let minY = Infinity;
  let maxY = -Infinity;
  extents.forEach((e, i) => {
    if (!u.series[i + 1].show || !Number.isFinite(e.minX)) return;
    minX = Math.min(minX, e.minX);
    maxX = Math.max(maxX, e.maxX);
    minY = Math.min(minY, e.minY);
    maxY = Math.max(maxY, e.maxY);
  });
  if (!Number.isFinite(minX)) return;
  const w = u.bbox.width || 1;
  const h = u.bbox.height || 1;
  const spanX = Math.max(maxX - minX, 0.5);
  const spanY = Math.max(maxY - minY, 0.5);
  const perPx = Math.max(spanX / w, spanY / h) * 1.08;
  const cx = (minX + maxX) / 2;
  const cy = (minY + maxY) / 2;
  const x = { min: cx - (perPx * w) / 2, max: cx + (perPx * w) / 2 };
  const y = { min: cy - (perPx * h) / 2, max: cy + (perPx * h) / 2 };
  const close = (sc, r) => Math.abs(sc.min - r.min) + Math.abs(sc.max - r.max) < 1e-9 * (1 + Math.abs(r.max - r.min));
  // Setting the scales can resize the axes, which calls this again: only set what changed.
  if (u._equalAspectBusy || (close(u.scales.x, x) && close(u.scales.y, y))) return;
  u._equalAspectBusy = true;
  try {
    u.batch(() => {
      u.setScale('x', x);
      u.setScale('y', y);
    });
  } finally {
    u._equalAspectBusy = false;
  }
}

function plotWidth(node) {
  return Math.max(280, Math.floor((node.clientWidth || node.parentElement.clientWidth || 600) - 18));
}

function metres(u, v) {
  return v === null || v === undefined ? '—' : `${v.toFixed(3)} m`;
}

function drawPlots(r) {
  const uPlot = window.uPlot;
  destroyPlots();
  if (!uPlot) {
    say($.resultError, 'The plotting library (uPlot) did not load.', 'error');
    return;
  }
  const c = r.curves || {};
  const t = c.t || [];

  // Cumulative translation error over time, both methods.
  const errorOpts = {
    width: plotWidth($.plotError),
    height: 400,
    title: `Cumulative translation error · ${r.trial}`,
    scales: { x: { time: false } },
    axes: [
      { label: 'time (s)', stroke: '#4b5563', grid: { stroke: '#eceff3' } },
      { label: 'cumulative error (m)', stroke: '#4b5563', grid: { stroke: '#eceff3' }, size: 60 },
    ],
    series: [
      { label: 'time', value: (u, v) => (v === null || v === undefined ? '—' : `${v.toFixed(2)} s`) },
      { label: 'Manifold', stroke: COLOURS.manifold, width: 2, value: metres, points: { show: false } },
      {
        label: 'Double integration',
        stroke: COLOURS.double_integration,
        width: 2,
        value: metres,
        points: { show: false },
      },
    ],
    legend: { show: true },
    cursor: { drag: { x: true, y: false } },
    hooks: { draw: [(u) => record('error', u)] },
  };
  plots.error = new uPlot(errorOpts, [t, c.manifold_error_m || [], c.double_integration_error_m || []], $.plotError);

  // The trajectories on the plane, equal aspect.
  const xy = (list) => [list.map((p) => p[0]), list.map((p) => p[1])];
  const data = [null, xy(c.truth || []), xy(c.manifold || []), xy(c.double_integration || [])];
  const extents = data.slice(1).map(([xs, ys]) => extent(xs, ys));
  const line = (label, stroke, width, dash) => ({
    label,
    stroke,
    width,
    dash,
    paths: xyPaths,
    points: { show: false },
    facets: [
      { scale: 'x', auto: true },
      { scale: 'y', auto: true },
    ],
  });
  const trajOpts = {
    mode: 2,
    width: plotWidth($.plotTrajectory),
    height: 400,
    title: `Trajectories on the plane · ${r.trial}`,
    scales: { x: { time: false }, y: {} },
    axes: [
      { label: 'x (m)', stroke: '#4b5563', grid: { stroke: '#eceff3' } },
      { label: 'y (m)', stroke: '#4b5563', grid: { stroke: '#eceff3' }, size: 60 },
    ],
    series: [
      {},
      line('True (optical)', COLOURS.truth, 2.5, null),
      line('Manifold', COLOURS.manifold, 2, null),
      line('Double integration', COLOURS.double_integration, 2, [6, 4]),
    ],
    legend: { show: true, live: false },
    cursor: { show: false, drag: { x: false, y: false } },
    hooks: {
      ready: [(u) => equalAspect(u, extents)],
      setSeries: [(u) => equalAspect(u, extents)],
      setSize: [(u) => equalAspect(u, extents)],
      draw: [(u) => record('trajectory', u)],
    },
  };
  plots.trajectory = new uPlot(trajOpts, data, $.plotTrajectory);
}

function onResize() {
  if (resizeQueued) return;
  resizeQueued = true;
  requestAnimationFrame(() => {
    resizeQueued = false;
    if (plots.error) plots.error.setSize({ width: plotWidth($.plotError), height: 400 });
    if (plots.trajectory) plots.trajectory.setSize({ width: plotWidth($.plotTrajectory), height: 400 });
  });
}

// ---------------------------------------------------------------------------------------------

function init() {
  for (const [k, id] of Object.entries({
    form: 'evaluation-form',
    subject: 'evaluation-subject',
    version: 'evaluation-version',
    sessions: 'evaluation-sessions',
    submit: 'evaluation-submit',
    formError: 'evaluation-form-error',
    running: 'evaluation-running',
    list: 'evaluation-list',
    result: 'evaluation-result',
    resultError: 'evaluation-error',
    title: 'evaluation-title',
    meta: 'evaluation-meta',
    summary: 'evaluation-summary',
    table: 'evaluation-table',
    session: 'evaluation-session',
    plotError: 'plot-error',
    plotTrajectory: 'plot-trajectory',
  })) {
    $[k] = document.getElementById(id);
  }
  $.tbody = $.table.querySelector('tbody');
  $.tfoot = $.table.querySelector('tfoot');
  $.form.addEventListener('submit', submit);
  $.subject.addEventListener('change', () => {
    setCurrentSubject(Number($.subject.value));
    refreshForm();
  });
  $.session.addEventListener('change', () => choose(Number($.session.value)));
  if (typeof ResizeObserver !== 'undefined') {
    resizeObserver = new ResizeObserver(onResize);
    resizeObserver.observe($.result);
  }
  onSubjects(() => {
    if (active) fillSubjectSelect($.subject, $.subject.value || undefined);
  });
  initialised = true;
}

export async function enter(arg) {
  if (!initialised) init();
  const wasActive = active;
  active = true;
  try {
    await loadSubjects();
  } catch {
    return;
  }
  const id = arg ? Number(arg) : null;
  if (!wasActive) {
    const ev = id ? cache.get(id) : null;
    fillSubjectSelect($.subject, ev ? ev.subject_id : undefined);
    refreshForm();
  }
  if (id) await open(id);
}

export function leave() {
  active = false;
}
