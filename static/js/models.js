// Models (#/models): a subject's model versions with their method, training summary and
// parameters, which one is active (and activating another), and a training form that queues a job and follows its
// progress.

import { api } from './api.js';
import { el, num, dateTime, say } from './util.js';
import { loadSubjects, fillSubjectSelect, setCurrentSubject, onSubjects } from './subjects.js';

const POLL_MS = 500;

let initialised = false;
let active = false;
const $ = {};
let pollTimer = 0;
let job = null; // the job being followed
let loadSeq = 0;

function clustersParam(c) {
  if (c === null || c === undefined) return '—';
  if (typeof c === 'number') return `k = ${c}`;
  if (typeof c === 'object') {
    if ('fraction' in c) return `k = ${+(c.fraction * 100).toFixed(3)} % of points`;
    const [k, v] = Object.entries(c)[0] || [];
    if (k !== undefined) return `k = ${v}`;
  }
  return String(c);
}

function trainingError(summary) {
  const rmse = summary.training_rmse_m_per_s;
  const step = summary.training_mean_step_error_m;
  const parts = [];
  if (Array.isArray(rmse)) parts.push(`RMSE ${rmse.map((v) => num(v, 3)).join(' / ')} m/s (x / y / z)`);
  else if (typeof rmse === 'number') parts.push(`RMSE ${num(rmse, 3)} m/s`);
  if (typeof step === 'number') parts.push(`mean step error ${num(step * 1000, 2)} mm`);
  return parts.length ? parts : ['—'];
}

function row(subjectId, m) {
  const s = m.summary || {};
  const p = m.params || {};
  const activate = m.active
    ? el('span', { class: 'badge ok' }, 'active')
    : el(
        'button',
        {
          type: 'button',
          class: 'small activate',
          dataset: { version: m.version },
          onclick: (e) => activateVersion(subjectId, m.version, e.currentTarget),
        },
        'Activate',
      );
  return el(
    'tr',
    { dataset: { version: m.version }, class: m.active ? 'active-row' : null },
    el('td', { class: 'num' }, `v${m.version}`),
    el('td', { class: 'method', dataset: { method: m.method || 'manifold' } }, m.method || 'manifold'),
    el('td', {}, dateTime(m.created_at)),
    el('td', {}, (m.session_ids || []).map((id) => `#${id}`).join(', ')),
    el('td', { class: 'num' }, s.points ?? '—'),
    el('td', { class: 'num' }, s.clusters ?? '—'),
    el(
      'td',
      { class: 'num' },
      typeof s.explained_variance === 'number' ? `${num(s.explained_variance * 100, 1)} %` : '—',
    ),
    el('td', {}, ...trainingError(s).map((t) => el('div', {}, t))),
    el(
      'td',
      {},
      el('div', {}, `${p.features ?? '—'}, d = ${p.latent_dim ?? '—'}`),
      el('div', { class: 'muted' }, clustersParam(p.clusters)),
    ),
    el('td', {}, activate),
  );
}

async function activateVersion(subjectId, version, button) {
  button.disabled = true;
  say($.tableError, '');
  try {
    await api(`/subjects/${subjectId}/models/${version}/activate`, { method: 'POST' });
    await loadSubjects(true).catch(() => {});
    await refresh();
  } catch (err) {
    button.disabled = false;
    say($.tableError, `Could not activate v${version}: ${err.message}`, 'error');
  }
}

async function refresh() {
  const id = Number($.subject.value);
  const seq = ++loadSeq;
  if (!id) {
    $.tbody.replaceChildren(el('tr', {}, el('td', { colspan: 10, class: 'empty' }, 'No subject.')));
    $.sessions.replaceChildren();
    return;
  }
  say($.tableError, '');
  try {
    const [models, sessions] = await Promise.all([
      api(`/subjects/${id}/models`),
      api(`/subjects/${id}/sessions`),
    ]);
    if (seq !== loadSeq) return;
    const rows = (models || []).slice().reverse().map((m) => row(id, m));
    if (!rows.length) {
      rows.push(el('tr', {}, el('td', { colspan: 10, class: 'empty' }, 'No models yet: train one below.')));
    }
    $.tbody.replaceChildren(...rows);
    fillSessions(sessions || []);
  } catch (err) {
    if (seq !== loadSeq) return;
    $.tbody.replaceChildren();
    say($.tableError, err.message, 'error');
  }
}

function fillSessions(sessions) {
  const checked = new Set(
    [...$.sessions.querySelectorAll('input:checked')].map((i) => Number(i.value)),
  );
  const items = sessions.map((s) =>
    el(
      'label',
      { class: 'check' },
      el('input', {
        type: 'checkbox',
        name: 'train-session',
        value: s.id,
        checked: checked.has(s.id),
      }),
      ` ${s.name} `,
      el('span', { class: 'muted' }, `#${s.id} · ${s.frames} frames · ${num(s.duration_s, 1)} s`),
    ),
  );
  if (!items.length) items.push(el('p', { class: 'muted' }, 'No sessions: upload some on the Sessions page.'));
  $.sessions.replaceChildren(...items);
}

function showJob(j) {
  $.progress.hidden = false;
  $.progress.value = Number(j.progress) || 0;
  const pct = Math.round((Number(j.progress) || 0) * 100);
  let text = `Job #${j.id}: ${j.status}`;
  if (j.stage && j.stage !== j.status) text += ` · ${j.stage}`;
  text += ` · ${pct} %`;
  if (j.status === 'done' && j.model_version) text += ` · model v${j.model_version}`;
  say($.status, text, j.status === 'done' ? 'ok' : j.status === 'failed' ? 'error' : '');
  $.progress.dataset.status = j.status;
  if (j.status === 'failed') say($.error, `Training failed: ${j.error || 'no reason given'}`, 'error');
}

async function poll() {
  clearTimeout(pollTimer);
  if (!job) return;
  try {
    const j = await api(`/jobs/${job.id}`);
    job = j;
    showJob(j);
    if (j.status === 'done' || j.status === 'failed') {
      const subjectId = j.subject_id;
      job = null;
      $.submit.disabled = false;
      if (j.status === 'done') {
        await loadSubjects(true).catch(() => {});
        if (Number($.subject.value) === subjectId) await refresh();
      }
      return;
    }
  } catch (err) {
    say($.error, `Could not read the job: ${err.message}`, 'error');
    if (err.status === 401 || err.status === 404) {
      job = null;
      $.submit.disabled = false;
      return;
    }
  }
  pollTimer = setTimeout(poll, POLL_MS);
}

async function train(e) {
  e.preventDefault();
  const id = Number($.subject.value);
  const ids = [...$.sessions.querySelectorAll('input:checked')].map((i) => Number(i.value));
  say($.error, '');
  if (!id) return;
  if (!ids.length) {
    say($.error, 'Choose at least one session to train on.', 'error');
    return;
  }
  const body = { session_ids: ids, method: $.method.value, features: $.features.value };
  const seed = $.seed.value.trim();
  if (seed !== '') body.seed = Number(seed);
  const latent = $.latent.value.trim();
  if (latent !== '') body.latent_dim = Number(latent);
  const clusters = $.clusters.value.trim();
  if (clusters !== '') body.clusters = Number(clusters);
  $.submit.disabled = true;
  try {
    job = await api(`/subjects/${id}/models`, { method: 'POST', json: body });
    showJob(job);
    pollTimer = setTimeout(poll, POLL_MS);
  } catch (err) {
    $.submit.disabled = false;
    const field = err.details && err.details.field ? ` (${err.details.field})` : '';
    say($.error, `${err.message}${field}`, 'error');
  }
}

function init() {
  for (const [k, id] of Object.entries({
    subject: 'models-subject',
    table: 'models-table',
    tableError: 'models-error',
    form: 'train-form',
    sessions: 'train-sessions',
    method: 'train-method',
    features: 'train-features',
    seed: 'train-seed',
    latent: 'train-latent-dim',
    clusters: 'train-clusters',
    submit: 'train-submit',
    progress: 'train-progress',
    status: 'train-status',
    error: 'train-error',
  })) {
    $[k] = document.getElementById(id);
  }
  $.tbody = $.table.querySelector('tbody');
  $.subject.addEventListener('change', () => {
    setCurrentSubject(Number($.subject.value));
    $.sessions.replaceChildren();
    refresh();
  });
  $.form.addEventListener('submit', train);
  onSubjects(() => {
    if (active) fillSubjectSelect($.subject, $.subject.value || undefined);
  });
  initialised = true;
}

export async function enter() {
  if (!initialised) init();
  active = true;
  try {
    await loadSubjects();
  } catch {
    return;
  }
  fillSubjectSelect($.subject);
  refresh();
}

export function leave() {
  active = false;
}
