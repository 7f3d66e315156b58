// Sites (#/sites): the list of sites, a form to create one or change its settings (name, floors,
// scale, origin; POST or PUT /sites), uploading its plan image (PUT /sites/{id}/plan, the raw
// file with its Content-Type) and deleting a site. The server's validation errors are shown
// next to the form, naming the field. Operators see the list; the forms answer their 403.

import { api } from './api.js';
import { el, num, dateTime, say } from './util.js';
import { loadSites, cachedSites, siteById, replaceSite, removeSite, onSites } from './plans.js';

let initialised = false;
let active = false;
let editing = null; // the id of the site the form changes, or null for a new one
const $ = {};

const MEDIA = { png: 'image/png', jpg: 'image/jpeg', jpeg: 'image/jpeg', svg: 'image/svg+xml' };

function errorText(err) {
  const field = err.details && err.details.field;
  return field ? `${err.message} (field: ${field})` : err.message;
}

function floorsText(site) {
  return site.floors.map((f) => `${f.name} [${num(f.base_m, 1)}, ${num(f.base_m + f.height_m, 1)}) m`).join(' · ');
}

function row(site) {
  const edit = el('button', { type: 'button', class: 'small ghost' }, 'Edit');
  edit.addEventListener('click', () => startEdit(site.id));
  const del = el('button', { type: 'button', class: 'small ghost site-delete' }, 'Delete');
  del.addEventListener('click', () => remove(del, site));
  const plan = site.plan
    ? `${site.plan.media_type.replace('image/', '')}, ${site.plan.width_px} × ${site.plan.height_px} px`
    : 'none';
  return el(
    'tr',
    { dataset: { siteId: site.id } },
    el('td', { class: 'num' }, `#${site.id}`),
    el('td', {}, site.name),
    el('td', {}, floorsText(site)),
    el('td', {}, plan),
    el('td', { class: 'num' }, String(site.scale_m)),
    el('td', {}, `${site.origin_px[0]}, ${site.origin_px[1]}`),
    el('td', { class: 'num' }, String(site.zones.length)),
    el('td', {}, dateTime(site.updated_at)),
    el('td', { class: 'actions' }, edit, ' ', del),
  );
}

function render() {
  const list = cachedSites();
  const rows = list.map(row);
  if (!rows.length) rows.push(el('tr', {}, el('td', { colspan: 9, class: 'empty' }, 'No sites yet: create one below.')));
  $.tbody.replaceChildren(...rows);
  const chosen = $.planSite.value;
  $.planSite.replaceChildren(
    ...(list.length ? list.map((s) => el('option', { value: s.id }, s.name)) : [el('option', { value: '' }, 'create a site first')]),
  );
  if (chosen && siteById(chosen)) $.planSite.value = chosen;
  $.planSite.disabled = !list.length;
  $.planSubmit.disabled = !list.length;
}

/** The floors textarea: "name, base, height" lines. */
function parseFloors(text) {
  const floors = [];
  const lines = text.split('\n').map((l) => l.trim()).filter(Boolean);
  for (const [i, line] of lines.entries()) {
    const parts = line.split(',').map((p) => p.trim());
    const base = Number(parts[parts.length - 2]);
    const height = Number(parts[parts.length - 1]);
    const name = parts.slice(0, -2).join(', ');
    if (parts.length < 3 || !name || !Number.isFinite(base) || !Number.isFinite(height)) {
      throw new Error(`floor line ${i + 1} ("${line}") is not "name, base, height"`);
    }
    floors.push({ name, base_m: base, height_m: height });
  }
  if (!floors.length) throw new Error('give at least one floor');
  return floors;
}

function request() {
  return {
    name: $.name.value.trim(),
    floors: parseFloors($.floors.value),
    scale_m: Number($.scale.value),
    origin_px: [Number($.col.value), Number($.row.value)],
  };
}

async function submit() {
  say($.formError, '');
  say($.status, '');
  let body;
  try {
    body = request();
  } catch (err) {
    say($.formError, err.message, 'error');
    return;
  }
  $.submit.disabled = true;
  try {
    const site = editing
      ? await api(`/sites/${editing}`, { method: 'PUT', json: body })
      : await api('/sites', { method: 'POST', json: body });
    replaceSite(site);
    say($.status, `${editing ? 'Saved' : 'Created'} site #${site.id} (${site.name}).`, 'ok');
    $.planSite.value = String(site.id);
    stopEdit();
  } catch (err) {
    say($.formError, errorText(err), 'error');
  } finally {
    $.submit.disabled = false;
  }
}

function startEdit(id) {
  const s = siteById(id);
  if (!s) return;
  editing = s.id;
  $.title.textContent = `Edit site #${s.id}`;
  $.submit.textContent = 'Save site';
  $.cancel.hidden = false;
  $.name.value = s.name;
  $.scale.value = String(s.scale_m);
  $.col.value = String(s.origin_px[0]);
  $.row.value = String(s.origin_px[1]);
  $.floors.value = s.floors.map((f) => `${f.name}, ${f.base_m}, ${f.height_m}`).join('\n');
  say($.formError, '');
  $.name.focus();
}

function stopEdit() {
  editing = null;
  $.title.textContent = 'New site';
  $.submit.textContent = 'Create site';
  $.cancel.hidden = true;
}

function mediaType(file) {
  const ext = (file.name.split('.').pop() || '').toLowerCase();
  return MEDIA[ext] || file.type || 'application/octet-stream';
}

async function uploadPlan() {
  say($.planError, '');
  say($.planStatus, '');
  const id = Number($.planSite.value);
  const file = $.planFile.files && $.planFile.files[0];
  if (!id || !file) {
    say($.planError, 'Choose a site and an image file.', 'error');
    return;
  }
  $.planSubmit.disabled = true;
  try {
    const site = await api(`/sites/${id}/plan`, { method: 'PUT', body: file, contentType: mediaType(file) });
    replaceSite(site);
    say($.planStatus, `Plan of ${site.name}: ${site.plan.width_px} × ${site.plan.height_px} px.`, 'ok');
  } catch (err) {
    say($.planError, errorText(err), 'error');
  } finally {
    $.planSubmit.disabled = false;
  }
}

async function remove(button, site) {
  if (button.dataset.confirm !== '1') {
    button.dataset.confirm = '1';
    button.textContent = 'Confirm delete';
    button.classList.add('danger');
    return;
  }
  button.disabled = true;
  try {
    await api(`/sites/${site.id}`, { method: 'DELETE' });
    removeSite(site.id);
    if (editing === site.id) stopEdit();
  } catch (err) {
    say($.error, `Site #${site.id} was not deleted: ${errorText(err)}`, 'error');
    button.disabled = false;
  }
}

function init() {
  for (const [k, id] of Object.entries({
    tbody: 'sites-table',
    error: 'sites-error',
    form: 'site-form',
    title: 'site-form-title',
    name: 'site-name',
    scale: 'site-scale',
    col: 'site-origin-col',
    row: 'site-origin-row',
    floors: 'site-floors',
    submit: 'site-submit',
    cancel: 'site-cancel',
    status: 'site-status',
    formError: 'site-form-error',
    planForm: 'plan-form',
    planSite: 'plan-site',
    planFile: 'plan-file',
    planSubmit: 'plan-submit',
    planStatus: 'plan-status',
    planError: 'plan-error',
  })) {
    $[k] = document.getElementById(id);
  }
  $.tbody = $.tbody.querySelector('tbody');
  $.form.addEventListener('submit', (e) => {
    e.preventDefault();
    submit();
  });
  $.cancel.addEventListener('click', stopEdit);
  $.planForm.addEventListener('submit', (e) => {
    e.preventDefault();
    uploadPlan();
  });
  onSites(() => {
    if (active) render();
  });
  initialised = true;
}

export async function enter() {
  if (!initialised) init();
  active = true;
  say($.error, '');
  render();
  try {
    await loadSites(true);
  } catch (err) {
    say($.error, errorText(err), 'error');
  }
}

export function leave() {
  active = false;
}
