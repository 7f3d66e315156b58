// The subjects, shared by the views: one cached list, the subject last chosen (kept across pages
// and reloads), and filling a <select> with them.

import { api } from './api.js';
import { el } from './util.js';

const CURRENT_KEY = 'posetrack.subject';
let subjects = [];
let loaded = null;
const listeners = new Set();

/** The subjects (cached; `force` fetches again). */
export async function loadSubjects(force = false) {
  if (!loaded || force) {
    loaded = api('/subjects').then(
      (list) => {
        subjects = list || [];
        for (const fn of listeners) fn(subjects);
        return subjects;
      },
      (err) => {
        loaded = null;
        throw err;
      },
    );
  }
  return loaded;
}

export function cachedSubjects() {
  return subjects;
}

export function subjectById(id) {
  return subjects.find((s) => s.id === Number(id)) || null;
}

/** Calls `fn(subjects)` whenever the list is fetched again. */
export function onSubjects(fn) {
  listeners.add(fn);
}

export function currentSubjectId() {
  const v = Number(localStorage.getItem(CURRENT_KEY));
  if (v && subjects.some((s) => s.id === v)) return v;
  return subjects.length ? subjects[0].id : null;
}

export function setCurrentSubject(id) {
  if (id) localStorage.setItem(CURRENT_KEY, String(id));
}

/** Fills a <select> with the subjects and selects `selected` (default: the current subject). */
export function fillSubjectSelect(select, selected = currentSubjectId()) {
  const options = subjects.map((s) =>
    el('option', { value: s.id }, `${s.name} (#${s.id})`),
  );
  if (!options.length) options.push(el('option', { value: '' }, 'no subjects yet'));
  select.replaceChildren(...options);
  if (selected && subjects.some((s) => s.id === Number(selected))) select.value = String(selected);
  select.disabled = !subjects.length;
}

export function forgetSubjects() {
  subjects = [];
  loaded = null;
}
