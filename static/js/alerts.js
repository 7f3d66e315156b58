// The safety alerts (issue 13): the open alerts and a short list of recent ones, the alert panel
// on the live view, the count badge in the top bar (on every page), acknowledging, and the alarm
// sound. The live view feeds it from the operator socket (`snapshot` and `alert` messages); on
// the other pages it polls GET /alerts?active=true so the badge and the sound stay current.
//
// Alarms (fall, motionless alarm, lying, stream lost) are red and pulse until acknowledged; the
// others (the motionless pre-alert, novel motion, zones) are amber. While any alarm is open and
// unacknowledged a Web Audio beep repeats, unless muted (kept in localStorage).

import { api } from './api.js';
import { probe } from './probe.js';
import { el, clock, num } from './util.js';
import { subjectById, onSubjects } from './subjects.js';

export const ALARM_KINDS = new Set(['fall', 'motionless_alarm', 'lying', 'stream_lost']);
const KIND_TEXT = {
  fall: 'Fall',
  lying: 'Lying',
  motionless_pre: 'Motionless (pre-alert)',
  motionless_alarm: 'Motionless — ALARM',
  stream_lost: 'Stream lost',
  novel: 'Novel motion',
  zone: 'Zone',
};
/** Timeline and map colours per kind (history). */
export const KIND_COLOUR = {
  fall: '#dc2626',
  lying: '#b91c1c',
  motionless_pre: '#d97706',
  motionless_alarm: '#991b1b',
  stream_lost: '#7f1d1d',
  novel: '#f97316',
  zone: '#7c3aed',
};
const RECENT_KEEP = 8;
const POLL_MS = 5000;
const BEEP_EVERY_MS = 1400;
const MUTE_KEY = 'posetrack.alerts.muted';

/** id -> alert, the open ones. */
const open = new Map();
/** Cleared alerts, newest first. */
let recent = [];
const listeners = new Set();

let feedAttached = false;
let pollTimer = 0;
let pollSeq = 0;
let signedIn = false;
let tickTimer = 0;
let beepTimer = 0;
let audio = null;
let muted = false;
const $ = {};

probe.alertBeeps = probe.alertBeeps || 0;

export function isAlarm(a) {
  return ALARM_KINDS.has(a.kind);
}

/** The kind in words ("Zone: Stairwell B" for a zone). */
export function kindText(a) {
  if (a.kind === 'zone') {
    const zone = a.detail && a.detail.zone;
    return zone ? `Zone: ${zone}` : 'Zone';
  }
  if (a.kind === 'stream_lost' && a.detail && a.detail.reason) {
    return `Stream lost (${a.detail.reason === 'disconnected' ? 'disconnected' : 'silent'})`;
  }
  return KIND_TEXT[a.kind] || a.kind;
}

function subjectName(id) {
  const s = subjectById(id);
  return s ? s.name : `subject ${id}`;
}

function ackText(ack) {
  return `Acknowledged by ${ack.label || `token #${ack.token_id}`} at ${clock(ack.at)}`;
}

function ago(ms) {
  const s = Math.max(0, Math.round((Date.now() - ms) / 1000));
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${String(s % 60).padStart(2, '0')} s`;
  return `${Math.floor(s / 3600)} h ${String(Math.floor((s % 3600) / 60)).padStart(2, '0')} min`;
}

/** The open alerts, newest first. */
export function openAlerts() {
  return [...open.values()].sort((a, b) => b.started_at - a.started_at || b.id - a.id);
}

/** The subjects with an open, unacknowledged alarm (their markers get the red ring). */
export function alarmSubjects() {
  const ids = new Set();
  for (const a of open.values()) if (isAlarm(a) && !a.acknowledgement) ids.add(a.subject_id);
  return ids;
}

/** The zone ids an open zone alert says someone is inside. */
export function occupiedZones() {
  const ids = new Set();
  for (const a of open.values()) {
    if (a.kind === 'zone' && a.detail && a.detail.zone_id !== undefined) ids.add(Number(a.detail.zone_id));
  }
  return ids;
}

/** Calls `fn()` after every change of the open alerts. */
export function onAlerts(fn) {
  listeners.add(fn);
}

function unackedAlarms() {
  let n = 0;
  for (const a of open.values()) if (isAlarm(a) && !a.acknowledgement) n++;
  return n;
}

// The panel -------------------------------------------------------------------------------------

function positionText(p) {
  if (!Array.isArray(p)) return '';
  return `x ${num(p[0], 1)}, y ${num(p[1], 1)}, z ${num(p[2], 1)} m`;
}

function detailText(a) {
  const d = a.detail || {};
  if (a.kind === 'zone' && d.site) {
    // The floor's name (an index from older servers).
    const floor = typeof d.floor === 'number' ? `floor ${d.floor + 1}` : d.floor;
    return floor ? `${d.site}, ${floor}` : d.site;
  }
  if (a.kind === 'stream_lost' && typeof d.last_t === 'number') return `last sample at t ${num(d.last_t, 1)} s`;
  return '';
}

function alertItem(a) {
  const li = el(
    'li',
    {
      class: `alert ${isAlarm(a) ? 'alarm' : 'warning'}`,
      dataset: {
        alertId: a.id,
        kind: a.kind,
        subjectId: a.subject_id,
        startedAt: a.started_at,
        startedT: a.started_t,
      },
    },
    el(
      'div',
      { class: 'alert-head' },
      el('strong', { class: 'alert-kind' }, kindText(a)),
      el('button', { type: 'button', class: 'link alert-subject', title: 'Follow on the map' }, subjectName(a.subject_id)),
    ),
    el(
      'div',
      { class: 'alert-meta' },
      el('span', { class: 'alert-since' }),
      el('span', { class: 'alert-where' }, positionText(a.position)),
      detailText(a) ? el('span', { class: 'alert-detail' }, detailText(a)) : null,
    ),
    el('div', { class: 'alert-ack' }),
    el('p', { class: 'alert-error error', role: 'alert', hidden: true }),
  );
  li.querySelector('.alert-subject').addEventListener('click', () => {
    for (const fn of followers) fn(a.subject_id);
  });
  updateItem(li, a);
  return li;
}

const followers = new Set();

/** Calls `fn(subjectId)` when an alert's subject is clicked (the live view follows it). */
export function onFollow(fn) {
  followers.add(fn);
}

function updateSince(li, a) {
  const t = `since ${clock(a.started_at)} (${ago(a.started_at)})`;
  const node = li.querySelector('.alert-since');
  if (node.textContent !== t) node.textContent = t;
}

function updateItem(li, a) {
  li.classList.toggle('unacked', !a.acknowledgement);
  li.dataset.state = a.acknowledgement ? 'acknowledged' : 'open';
  updateSince(li, a);
  const box = li.querySelector('.alert-ack');
  if (a.acknowledgement) {
    const text = ackText(a.acknowledgement);
    if (box.textContent !== text) {
      box.replaceChildren(el('span', { class: 'alert-acked' }, text));
    }
    return;
  }
  if (!box.querySelector('button')) {
    const b = el('button', { type: 'button', class: 'small ack-button' }, 'Acknowledge');
    b.addEventListener('click', () => acknowledge(a.id, li, b));
    box.replaceChildren(b);
  }
}

async function acknowledge(id, li, button) {
  const err = li.querySelector('.alert-error');
  err.hidden = true;
  button.disabled = true;
  button.textContent = 'Acknowledging…';
  try {
    const a = await api(`/alerts/${id}/acknowledge`, { method: 'POST', json: {}, quiet: true });
    // The `acknowledged` message usually comes first; the answer says the same.
    if (a && a.id === id) upsert(a, a.active ? null : 'cleared');
  } catch (e) {
    button.disabled = false;
    button.textContent = 'Acknowledge';
    err.textContent =
      e.status === 403 ? `Not acknowledged: ${e.message} (operators and admins acknowledge).` : `Not acknowledged: ${e.message}`;
    err.hidden = false;
  }
}

function renderOpen() {
  if (!$.list) return;
  const want = openAlerts();
  const have = new Map();
  for (const li of $.list.querySelectorAll('li.alert')) have.set(Number(li.dataset.alertId), li);
  const nodes = want.map((a) => {
    const li = have.get(a.id);
    if (li) {
      updateItem(li, a);
      return li;
    }
    return alertItem(a);
  });
  // Reorder only when needed: a node re-inserted counts as new for screen readers and observers.
  const current = [...$.list.children];
  const same = current.length === nodes.length && current.every((n, i) => n === nodes[i]);
  if (!same) {
    for (const li of current) if (!nodes.includes(li)) li.remove();
    nodes.forEach((li, i) => {
      if ($.list.children[i] !== li) $.list.insertBefore(li, $.list.children[i] || null);
    });
  }
  $.empty.hidden = nodes.length > 0;
}

function renderRecent() {
  if (!$.recent) return;
  $.recentBox.hidden = !recent.length;
  $.recentCount.textContent = String(recent.length);
  $.recent.replaceChildren(
    ...recent.map((a) =>
      el(
        'li',
        { class: `alert-recent-item ${isAlarm(a) ? 'alarm' : 'warning'}`, dataset: { alertId: a.id, kind: a.kind } },
        el('strong', {}, kindText(a)),
        ` · ${subjectName(a.subject_id)} · ${clock(a.started_at)}–${a.ended_at ? clock(a.ended_at) : '?'}`,
        a.acknowledgement ? ` · ${a.acknowledgement.label || 'acknowledged'}` : ' · not acknowledged',
      ),
    ),
  );
}

function renderBadge() {
  const n = open.size;
  const alarms = unackedAlarms();
  for (const node of [$.badge, $.count]) {
    if (!node) continue;
    node.textContent = String(n);
    node.hidden = n === 0 && node === $.badge;
    node.dataset.level = alarms ? 'alarm' : n ? 'warning' : 'none';
  }
  if ($.badge) {
    $.badge.title = n
      ? `${n} open alert${n === 1 ? '' : 's'}${alarms ? `, ${alarms} unacknowledged alarm${alarms === 1 ? '' : 's'}` : ''}`
      : 'No open alerts';
    $.badge.setAttribute('aria-label', $.badge.title);
  }
}

function publish() {
  probe.alerts = {
    open: openAlerts().map((a) => ({ id: a.id, kind: a.kind, subject_id: a.subject_id, acknowledged: !!a.acknowledgement })),
    recent: recent.map((a) => a.id),
    unackedAlarms: unackedAlarms(),
    muted,
    sound: audio ? audio.state : 'none',
  };
}

function changed() {
  renderOpen();
  renderRecent();
  renderBadge();
  updateSound();
  publish();
  for (const fn of listeners) fn();
}

// Changes ---------------------------------------------------------------------------------------

function toRecent(a) {
  recent = [a, ...recent.filter((r) => r.id !== a.id)].slice(0, RECENT_KEEP);
}

/** Records an alert as the server sent it; `event` is raised, cleared, acknowledged or null. */
function upsert(a, event) {
  if (event === 'cleared' || !a.active) {
    open.delete(a.id);
    toRecent(a);
  } else {
    const had = open.get(a.id);
    // A late `raised` must not undo an acknowledgement seen first.
    if (had && had.acknowledgement && !a.acknowledgement) a = { ...a, acknowledgement: had.acknowledgement };
    open.set(a.id, a);
  }
  // An acknowledgement of a recent alert updates it there too.
  const r = recent.findIndex((x) => x.id === a.id);
  if (r >= 0 && a.acknowledgement && !recent[r].acknowledgement) recent[r] = { ...recent[r], acknowledgement: a.acknowledgement };
}

/** An `alert` message of the operator socket. */
export function applyEvent(event, alert) {
  if (!alert || typeof alert.id !== 'number') return;
  if (event === 'acknowledged' && !open.has(alert.id) && !alert.active) {
    const r = recent.findIndex((x) => x.id === alert.id);
    if (r >= 0) recent[r] = alert;
  } else {
    upsert(alert, event);
  }
  changed();
}

/** The open alerts as a snapshot (or a poll) has them: replaces the open list. */
export function replaceOpen(list) {
  const seen = new Set();
  for (const a of list || []) {
    if (!a || typeof a.id !== 'number') continue;
    seen.add(a.id);
    upsert({ ...a, active: true }, null);
  }
  for (const [id, a] of open) {
    if (!seen.has(id)) {
      open.delete(id);
      toRecent({ ...a, active: false });
    }
  }
  changed();
}

// Sound -----------------------------------------------------------------------------------------

/** Creates or resumes the audio context: browsers allow it only after a user gesture. */
function unlockAudio() {
  const Ctx = window.AudioContext || window.webkitAudioContext;
  if (!Ctx) return;
  if (!audio) {
    try {
      audio = new Ctx();
    } catch {
      audio = null;
      return;
    }
  }
  if (audio.state === 'suspended') audio.resume().catch(() => {});
}

function beep() {
  if (!audio || audio.state !== 'running') return;
  const t0 = audio.currentTime + 0.01;
  for (const [dt, f] of [
    [0, 880],
    [0.22, 660],
  ]) {
    const osc = audio.createOscillator();
    const gain = audio.createGain();
    osc.type = 'square';
    osc.frequency.value = f;
    gain.gain.setValueAtTime(0.0001, t0 + dt);
    gain.gain.exponentialRampToValueAtTime(0.18, t0 + dt + 0.02);
    gain.gain.exponentialRampToValueAtTime(0.0001, t0 + dt + 0.18);
    osc.connect(gain).connect(audio.destination);
    osc.start(t0 + dt);
    osc.stop(t0 + dt + 0.2);
  }
  probe.alertBeeps++;
  if ($.sound) $.sound.dataset.beeps = String(probe.alertBeeps);
}

function updateSound() {
  const want = signedIn && !muted && unackedAlarms() > 0;
  if (want && !beepTimer) {
    beep();
    beepTimer = setInterval(() => {
      if (!muted && unackedAlarms() > 0) beep();
    }, BEEP_EVERY_MS);
  } else if (!want && beepTimer) {
    clearInterval(beepTimer);
    beepTimer = 0;
  }
  if ($.sound) {
    $.sound.setAttribute('aria-pressed', String(muted));
    $.sound.textContent = muted ? 'Sound off' : 'Sound on';
    $.sound.title = muted
      ? 'The alarm beep is muted: click to hear it again'
      : audio && audio.state === 'running'
        ? 'An alarm beeps until it is acknowledged: click to mute'
        : 'The alarm beep starts after your first click or key press on the page: click to mute';
    $.sound.classList.toggle('muted', muted);
  }
}

function setMuted(on) {
  muted = on;
  try {
    localStorage.setItem(MUTE_KEY, on ? '1' : '0');
  } catch {
    // private mode: not kept
  }
  updateSound();
  publish();
}

// Feeds -----------------------------------------------------------------------------------------

async function poll() {
  clearTimeout(pollTimer);
  if (!signedIn || feedAttached) return;
  const seq = ++pollSeq;
  try {
    const list = await api('/alerts', { query: { active: true, limit: 1000 }, quiet: true });
    if (seq === pollSeq && !feedAttached) replaceOpen(list);
  } catch {
    // keep what we have; the next poll tries again
  }
  if (signedIn && !feedAttached) pollTimer = setTimeout(poll, POLL_MS);
}

/** The live view's socket feeds the alerts (true) or not any more (false: poll instead). */
export function attachFeed(on) {
  feedAttached = on;
  pollSeq++;
  clearTimeout(pollTimer);
  if (!on) pollTimer = setTimeout(poll, 200);
}

/** Signed in (start polling, sound allowed) or out (forget everything). */
export function setSignedIn(on) {
  signedIn = on;
  if (!on) {
    open.clear();
    recent = [];
    clearTimeout(pollTimer);
    pollSeq++;
    changed();
  } else if (!feedAttached) {
    poll();
  }
}

/** Finds the panel's nodes (once). */
export function initAlerts() {
  Object.assign($, {
    badge: document.getElementById('alert-badge'),
    list: document.getElementById('alert-list'),
    empty: document.getElementById('alert-empty'),
    count: document.getElementById('alert-count'),
    sound: document.getElementById('alert-sound'),
    recent: document.getElementById('alert-recent-list'),
    recentBox: document.getElementById('alert-recent'),
    recentCount: document.getElementById('alert-recent-count'),
  });
  try {
    muted = localStorage.getItem(MUTE_KEY) === '1';
  } catch {
    muted = false;
  }
  if ($.sound) $.sound.addEventListener('click', () => setMuted(!muted));
  for (const type of ['pointerdown', 'keydown']) {
    document.addEventListener(type, () => {
      unlockAudio();
      setTimeout(updateSound, 50);
    }, { capture: true });
  }
  onSubjects(() => {
    // Names may have arrived.
    if ($.list) {
      for (const li of $.list.children) {
        const node = li.querySelector('.alert-subject');
        if (node) node.textContent = subjectName(Number(li.dataset.subjectId));
      }
    }
    renderRecent();
  });
  clearInterval(tickTimer);
  tickTimer = setInterval(() => {
    if (!$.list) return;
    for (const li of $.list.children) {
      const a = open.get(Number(li.dataset.alertId));
      if (a) updateSince(li, a);
    }
  }, 1000);
  changed();
}
