// Sessions (#/sessions): a subject's capture sessions with their summaries, the upload form
// (mocap or session files through the virtual sensors, multipart/form-data; the server's
// validation error is shown next to the form), and a small form to create a subject.

import { api } from './api.js';
import { el, num, dateTime, duration, say } from './util.js';
import {
  loadSubjects,
  fillSubjectSelect,
  setCurrentSubject,
  onSubjects,
  cachedSubjects,
} from './subjects.js';

let initialised = false;
let active = false;
const $ = {};
let loadSeq = 0;

function row(s) {
  return el(
    'tr',
    { dataset: { sessionId: s.id } },
    el('td', { class: 'num' }, `#${s.id}`),
    el('td', {}, s.name),
    el('td', {}, el('span', { class: 'badge' }, s.source)),
    el('td', { class: 'num' }, s.frames),
    el('td', { class: 'num' }, duration(s.duration_s)),
    el('td', { title: (s.devices || []).join(', ') }, `${(s.devices || []).length}: ${(s.devices || []).join(', ')}`),
    el('td', { class: 'num' }, s.distance_m === null || s.distance_m === undefined ? '—' : `${num(s.distance_m, 2)} m`),
    el('td', {}, s.has_ground_truth ? el('span', { class: 'badge ok' }, 'yes') : el('span', { class: 'badge' }, 'no')),
    el('td', {}, s.has_acceleration ? 'yes' : 'no'),
    el('td', {}, dateTime(s.created_at)),
  );
}

async function refresh() {
  const id = Number($.subject.value);
  const seq = ++loadSeq;
  say($.tableError, '');
  $.uploadSubmit.disabled = !id;
  if (!id) {
    $.tbody.replaceChildren(el('tr', {}, el('td', { colspan: 10, class: 'empty' }, 'Create a subject first.')));
    return;
  }
  try {
    const list = await api(`/subjects/${id}/sessions`);
    if (seq !== loadSeq) return;
    const rows = (list || []).map(row);
    if (!rows.length) rows.push(el('tr', {}, el('td', { colspan: 10, class: 'empty' }, 'No sessions yet.')));
    $.tbody.replaceChildren(...rows);
  } catch (err) {
    if (seq !== loadSeq) return;
    $.tbody.replaceChildren();
    say($.tableError, err.message, 'error');
  }
}

/** The part name for a file: one `asf` with `amc` parts, or `file` parts. */
function partName(file) {
  const n = file.name.toLowerCase();
  if (n.endsWith('.asf')) return 'asf';
  if (n.endsWith('.amc')) return 'amc';
  return 'file';
}

function showUploadError(err) {
  const d = (err && err.details) || {};
  const lines = [el('div', { class: 'error-message' }, err.message)];
  const facts = [];
  if (d.field !== undefined) facts.push(['field', d.field]);
  if (d.frame_index !== undefined) facts.push(['frame', d.frame_index]);
  if (d.file !== undefined) facts.push(['file', d.file]);
  if (d.line !== undefined) facts.push(['line', d.line]);
  if (facts.length) {
    lines.push(
      el(
        'dl',
        { class: 'error-details' },
        ...facts.flatMap(([k, v]) => [el('dt', {}, k), el('dd', { dataset: { detail: k } }, String(v))]),
      ),
    );
  }
  $.uploadError.replaceChildren(...lines);
  $.uploadError.hidden = false;
  if (err && err.status) $.uploadError.dataset.status = String(err.status);
}

function clearUploadError() {
  $.uploadError.replaceChildren();
  $.uploadError.hidden = true;
  delete $.uploadError.dataset.status;
}

async function upload(e) {
  e.preventDefault();
  const id = Number($.subject.value);
  const files = [...$.file.files];
  clearUploadError();
  say($.uploadStatus, '');
  if (!id) return;
  if (!files.length) {
    showUploadError({ message: 'Choose one or more files: .bvh, .json, .csv, or an .asf with its .amc files.' });
    return;
  }
  const form = new FormData();
  form.append('noise', $.noise.value);
  if ($.seed.value.trim() !== '') form.append('seed', $.seed.value.trim());
  for (const f of files) form.append(partName(f), f, f.name);
  $.uploadSubmit.disabled = true;
  say($.uploadStatus, `Uploading ${files.length} file${files.length === 1 ? '' : 's'}…`);
  try {
    const res = await api(`/subjects/${id}/sessions`, { method: 'POST', form });
    const stored = (res && res.sessions) || [];
    clearUploadError();
    say(
      $.uploadStatus,
      `Stored ${stored.length} session${stored.length === 1 ? '' : 's'}: ${stored.map((s) => `${s.name} (#${s.id})`).join(', ')}.`,
      'ok',
    );
    $.file.value = '';
    await refresh();
  } catch (err) {
    say($.uploadStatus, '');
    showUploadError(err);
  } finally {
    $.uploadSubmit.disabled = false;
  }
}

async function createSubject(e) {
  e.preventDefault();
  say($.subjectError, '');
  say($.subjectStatus, '');
  const name = $.subjectName.value.trim();
  if (!name) {
    say($.subjectError, 'A subject needs a name.', 'error');
    return;
  }
  const body = { name };
  const meta = $.subjectMeta.value.trim();
  if (meta) {
    try {
      body.metadata = JSON.parse(meta);
    } catch (err) {
      say($.subjectError, `Metadata is not JSON: ${err.message}`, 'error');
      return;
    }
  }
  $.subjectSubmit.disabled = true;
  try {
    const s = await api('/subjects', { method: 'POST', json: body });
    setCurrentSubject(s.id);
    await loadSubjects(true);
    fillSubjectSelect($.subject, s.id);
    $.subjectName.value = '';
    $.subjectMeta.value = '';
    say($.subjectStatus, `Created ${s.name} (#${s.id}).`, 'ok');
    await refresh();
  } catch (err) {
    const field = err.details && err.details.field ? ` (${err.details.field})` : '';
    say($.subjectError, `${err.message}${field}`, 'error');
  } finally {
    $.subjectSubmit.disabled = false;
  }
}

function init() {
  for (const [k, id] of Object.entries({
    subject: 'sessions-subject',
    table: 'sessions-table',
    tableError: 'sessions-error',
    uploadForm: 'upload-form',
    file: 'upload-file',
    noise: 'upload-noise',
    seed: 'upload-seed',
    uploadSubmit: 'upload-submit',
    uploadError: 'upload-error',
    uploadStatus: 'upload-status',
    subjectForm: 'subject-form',
    subjectName: 'subject-name',
    subjectMeta: 'subject-metadata',
    subjectSubmit: 'subject-submit',
    subjectError: 'subject-error',
    subjectStatus: 'subject-status',
  })) {
    $[k] = document.getElementById(id);
  }
  $.tbody = $.table.querySelector('tbody');
  $.subject.addEventListener('change', () => {
    setCurrentSubject(Number($.subject.value));
    clearUploadError();
    say($.uploadStatus, '');
    refresh();
  });
  $.uploadForm.addEventListener('submit', upload);
  $.subjectForm.addEventListener('submit', createSubject);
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
  if (!cachedSubjects().length) $.subjectName.focus();
  refresh();
}

export function leave() {
  active = false;
}
