// Tracks of stored sessions, on the history page: start a track job on a session (with or
// without optical positions) with a model version, follow its progress, list the subject's
// results, show one on the floor plan (history.js draws it and replays it) and download it as
// CSV, JSON or GeoJSON. Downloads are fetched with the token and saved from a blob: a plain link
// cannot carry the Authorization header.

import { api, getToken, ApiError } from './api.js';
import { el, num, duration, dateTime, say } from './util.js';
import { probe } from './probe.js';

const POLL_MS = 300;
const FORMATS = ['csv', 'json', 'geojson'];

const $ = {};
let subjectId = null;
let job = null;
let pollTimer = 0;
let loadSeq = 0;
let results = [];
let shownJob = null;
let showResult = () => {};

function errorText(err) {
  const field = err.details && err.details.field ? ` (${err.details.field})` : '';
  return `${err.message}${field}`;
}

/** The origin field, "lat,lon[,height]": null when empty; throws with a message when malformed. */
function originInput() {
  const text = $.origin.value.trim();
  if (!text) return null;
  const parts = text.split(',').map((p) => p.trim());
  const nums = parts.map(Number);
  if (parts.length < 2 || parts.length > 3 || parts.some((p) => p === '') || nums.some((v) => !Number.isFinite(v))) {
    throw new Error(`Origin: expected lat,lon or lat,lon,height in degrees and metres, got "${text}"`);
  }
  const o = { lat: nums[0], lon: nums[1] };
  if (nums.length === 3) o.height = nums[2];
  return o;
}

function fillSessions(sessions) {
  const keep = $.session.value;
  const opts = sessions.map((s) =>
    el(
      'option',
      { value: s.id },
      `${s.name} (#${s.id}) · ${num(s.duration_s, 1)} s · ${s.has_ground_truth ? 'with positions' : 'no positions'}`,
    ),
  );
  if (!opts.length) opts.push(el('option', { value: '' }, 'no sessions'));
  $.session.replaceChildren(...opts);
  if (keep && sessions.some((s) => String(s.id) === keep)) $.session.value = keep;
}

function fillVersions(models) {
  const opts = models.map((m) =>
    el('option', { value: m.version }, `v${m.version}${m.active ? ' (active)' : ''}`),
  );
  if (!opts.length) opts.push(el('option', { value: '' }, 'no model: train one'));
  $.version.replaceChildren(...opts);
  const active = models.find((m) => m.active);
  if (active) $.version.value = String(active.version);
}

function downloads(r) {
  return el(
    'span',
    { class: 'downloads' },
    FORMATS.map((f) =>
      el(
        'button',
        {
          type: 'button',
          class: 'small download',
          dataset: { jobId: r.job_id, format: f },
          title: f === 'geojson' ? 'GeoJSON: the origin above, else the one the track was started with' : '',
          onclick: () => download(r, f),
        },
        f === 'geojson' ? 'GeoJSON' : f.toUpperCase(),
      ),
    ),
  );
}

function row(r) {
  return el(
    'tr',
    { dataset: { jobId: r.job_id }, class: r.job_id === shownJob ? 'shown-row' : null },
    el('td', { class: 'num' }, `#${r.job_id}`),
    el('td', {}, r.session_id ? `${r.session_name} (#${r.session_id})` : `${r.session_name} (deleted)`),
    el('td', {}, `v${r.model_version}${r.calibration_id ? ` · calibration ${r.calibration_id}` : ''}`),
    el('td', { class: 'num' }, r.frames),
    el('td', { class: 'num' }, duration(r.duration_s)),
    el('td', { class: 'num' }, num(r.path_length_m, 2)),
    el('td', { class: 'num' }, num(r.mean_speed_m_s, 3)),
    el('td', { class: 'num' }, r.gaps),
    el('td', {}, dateTime(r.created_at)),
    el(
      'td',
      {},
      el('button', { type: 'button', class: 'small show', dataset: { jobId: r.job_id }, onclick: () => show(r) }, 'Show'),
    ),
    el('td', {}, downloads(r)),
  );
}

function renderResults() {
  const rows = results.map(row);
  if (!rows.length) rows.push(el('tr', {}, el('td', { colspan: 11, class: 'empty' }, 'No track results yet.')));
  $.tbody.replaceChildren(...rows);
  probe.tracks = { subjectId, results: results.length, shownJob };
}

/** Loads the subject's sessions, model versions and track results into the panel. */
export async function refreshTracks(id) {
  subjectId = Number(id) || null;
  const seq = ++loadSeq;
  say($.resultsError, '');
  if (!subjectId) return;
  try {
    const [sessions, models] = await Promise.all([
      api(`/subjects/${subjectId}/sessions`, { quiet: true }),
      api(`/subjects/${subjectId}/models`, { quiet: true }),
    ]);
    if (seq !== loadSeq) return;
    fillSessions(sessions || []);
    fillVersions(models || []);
    $.submit.disabled = !!job || !(sessions || []).length || !(models || []).length;
  } catch (err) {
    if (seq === loadSeq) say($.error, errorText(err), 'error');
  }
  try {
    const list = await api(`/subjects/${subjectId}/tracks`, { quiet: true });
    if (seq !== loadSeq) return;
    results = list || [];
    renderResults();
  } catch (err) {
    if (seq !== loadSeq) return;
    results = [];
    renderResults();
    const text = err.status === 403 ? 'Track results need an analyst token.' : errorText(err);
    say($.resultsError, text, 'error');
  }
}

function showJob(j) {
  $.progress.hidden = false;
  $.progress.value = Number(j.progress) || 0;
  $.progress.dataset.status = j.status;
  $.progress.dataset.jobId = String(j.id);
  const pct = Math.round((Number(j.progress) || 0) * 100);
  let text = `Track job #${j.id}: ${j.status}`;
  if (j.stage && j.stage !== j.status) text += ` · ${j.stage}`;
  text += ` · ${pct} %`;
  say($.status, text, j.status === 'done' ? 'ok' : j.status === 'failed' ? 'error' : '');
  if (j.status === 'failed') say($.error, `Tracking failed: ${j.error || 'no reason given'}`, 'error');
}

async function poll() {
  clearTimeout(pollTimer);
  if (!job) return;
  try {
    const j = await api(`/jobs/${job.id}`);
    job = j;
    showJob(j);
    if (j.status === 'done' || j.status === 'failed') {
      job = null;
      $.submit.disabled = false;
      if (j.status === 'done' && j.subject_id === subjectId) {
        await refreshTracks(subjectId);
        const r = results.find((x) => x.job_id === j.id);
        if (r) await show(r);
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

async function start(e) {
  e.preventDefault();
  say($.error, '');
  const sid = Number($.session.value);
  if (!subjectId || !sid) {
    say($.error, 'Choose a session to track.', 'error');
    return;
  }
  const body = {};
  if ($.version.value) body.model_version = Number($.version.value);
  try {
    const origin = originInput();
    if (origin) body.origin = origin;
  } catch (err) {
    say($.error, err.message, 'error');
    return;
  }
  $.submit.disabled = true;
  try {
    job = await api(`/subjects/${subjectId}/sessions/${sid}/track`, { method: 'POST', json: body });
    showJob(job);
    pollTimer = setTimeout(poll, POLL_MS);
  } catch (err) {
    $.submit.disabled = false;
    let text = errorText(err);
    if (err.details && err.details.missing_devices) text += `: missing ${err.details.missing_devices.join(', ')}`;
    say($.error, text, 'error');
  }
}

/** Loads a result's track (its JSON) and hands it to the floor plan. */
async function show(r) {
  say($.resultsError, '');
  try {
    const data = await api(`/jobs/${r.job_id}/track`, { query: { format: 'json' }, quiet: true });
    shownJob = r.job_id;
    renderResults();
    showResult(r, data);
  } catch (err) {
    say($.resultsError, errorText(err), 'error');
  }
}

async function download(r, format) {
  say($.resultsError, '');
  const url = new URL(`/api/v1/jobs/${r.job_id}/track`, location.origin);
  url.searchParams.set('format', format);
  try {
    const origin = format === 'geojson' ? originInput() : null;
    if (origin) for (const [k, v] of Object.entries(origin)) url.searchParams.set(k, String(v));
    const res = await fetch(url, { headers: { Authorization: `Bearer ${getToken()}` } });
    if (!res.ok) {
      const text = await res.text();
      let body = null;
      try {
        body = JSON.parse(text);
      } catch {
        body = null;
      }
      throw new ApiError(res.status, body, text);
    }
    const blob = await res.blob();
    const a = el('a', { href: URL.createObjectURL(blob), download: `${r.session_name}-track.${format}` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
    probe.trackDownload = { jobId: r.job_id, format, bytes: blob.size };
  } catch (err) {
    say($.resultsError, `Download (${format}): ${errorText(err)}`, 'error');
  }
}

/** Wires the panel; `onShow(result, trackJson)` draws a result. */
export function initTracks(onShow) {
  showResult = onShow;
  for (const [k, id] of Object.entries({
    form: 'track-form',
    session: 'track-session',
    version: 'track-version',
    origin: 'track-origin',
    submit: 'track-submit',
    progress: 'track-progress',
    status: 'track-status',
    error: 'track-error',
    table: 'track-results',
    resultsError: 'track-results-error',
  })) {
    $[k] = document.getElementById(id);
  }
  $.tbody = $.table.querySelector('tbody');
  $.form.addEventListener('submit', start);
}
