// The dashboard's entry: sign-in with a posetrack token (kept in localStorage), the messages for
// rejected tokens (401) and missing permissions (403), and hash routing between the views:
// #/live (default), #/history, #/models, #/evaluations[/ID], #/sessions, #/sites. The alert
// badge in the top bar (and the alarm sound) works on every page.

import { getToken, setToken, clearToken, onAuthError, neededRole, tokenSelf } from './api.js';
import { loadSubjects, forgetSubjects } from './subjects.js';
import { forgetSites } from './plans.js';
import { initAlerts, setSignedIn } from './alerts.js';
import * as live from './live.js';
import * as history from './history.js';
import * as models from './models.js';
import * as evaluations from './evaluations.js';
import * as sessions from './sessions.js';
import * as sites from './sites.js';
import { probe } from './probe.js';

const VIEWS = { live, history, models, evaluations, sessions, sites };
const TITLES = {
  live: 'Live',
  history: 'History',
  models: 'Models',
  evaluations: 'Evaluations',
  sessions: 'Sessions',
  sites: 'Sites',
};
const SIGN_IN = 'Sign in with a posetrack token to see the dashboard.';

let signedIn = false;
let current = null;

const byId = (id) => document.getElementById(id);

function message(text, kind = 'info') {
  const m = byId('auth-message');
  m.textContent = text || '';
  m.hidden = !text;
  m.dataset.kind = kind;
}

function forbidden(err, doing = 'do this') {
  const role = err.details && err.details.role;
  const need = neededRole(err, 'a different');
  return `${role ? `This ${role} token is` : 'This token is'} not allowed to ${doing}: it needs the ${need} role.`;
}

function showSignin(text, kind = 'info') {
  signedIn = false;
  if (current) VIEWS[current].leave();
  current = null;
  document.body.classList.add('signed-out');
  document.body.classList.remove('route-live');
  byId('signin').hidden = false;
  byId('app').hidden = true;
  byId('signout-button').hidden = true;
  byId('token-label').textContent = '';
  setSignedIn(false);
  message(text, kind);
  const input = byId('token-input');
  input.value = '';
  input.focus();
}

function showApp() {
  signedIn = true;
  document.body.classList.remove('signed-out');
  byId('signin').hidden = true;
  byId('app').hidden = false;
  byId('signout-button').hidden = false;
  const t = getToken();
  byId('token-label').textContent = t ? `token ${t.slice(0, 7)}…` : '';
  tokenSelf().then(
    (me) => {
      probe.role = me.role;
      const who = me.label ? `${me.label} · ${me.role}` : `token ${t.slice(0, 7)}… · ${me.role}`;
      if (getToken() === t) byId('token-label').textContent = who;
    },
    () => {
      probe.role = 'unknown';
    },
  );
  message('');
  setSignedIn(true);
  route();
}

async function signIn(token) {
  token = token.trim();
  if (!token) {
    showSignin(SIGN_IN);
    return;
  }
  setToken(token);
  forgetSubjects();
  forgetSites();
  byId('signin-button').disabled = true;
  try {
    await loadSubjects(true);
  } catch (err) {
    if (err.status === 401) {
      clearToken();
      showSignin('That token is not valid: the server rejected it. Check it and sign in again.', 'error');
    } else if (err.status === 403) {
      clearToken();
      showSignin(forbidden(err, 'use the dashboard'), 'error');
    } else {
      showSignin(`Could not reach posetrack: ${err.message}. Try again.`, 'error');
    }
    return;
  } finally {
    byId('signin-button').disabled = false;
  }
  showApp();
}

function signOut() {
  clearToken();
  forgetSubjects();
  forgetSites();
  showSignin(`Signed out. ${SIGN_IN}`);
}

onAuthError((err) => {
  if (!signedIn) return; // the sign-in reports its own
  if (err.status === 401) {
    clearToken();
    forgetSubjects();
    forgetSites();
    showSignin(
      `Your token is not valid any more (the server answered: ${err.message}). Sign in with a valid token.`,
      'error',
    );
  } else if (err.status === 403) {
    message(forbidden(err), 'warn');
  }
});

function parseHash() {
  const h = location.hash.replace(/^#\/?/, '');
  const [name, ...rest] = h.split('/');
  return [name || 'live', rest.join('/')];
}

function route() {
  if (!signedIn) return;
  const [name, arg] = parseHash();
  if (!VIEWS[name]) {
    location.replace('#/live');
    return;
  }
  if (current !== name) {
    if (current) VIEWS[current].leave();
    current = name;
    // A permission message belongs to the page it came from.
    if (byId('auth-message').dataset.kind === 'warn') message('');
  }
  for (const section of document.querySelectorAll('#app > .view')) {
    section.hidden = section.id !== `view-${name}`;
  }
  for (const a of document.querySelectorAll('#nav a')) {
    const on = a.id === `nav-${name}`;
    a.classList.toggle('active', on);
    if (on) a.setAttribute('aria-current', 'page');
    else a.removeAttribute('aria-current');
  }
  document.body.classList.toggle('route-live', name === 'live');
  document.title = `${TITLES[name]} · posetrack`;
  VIEWS[name].enter(arg);
}

function start() {
  initAlerts();
  byId('signin-form').addEventListener('submit', (e) => {
    e.preventDefault();
    signIn(byId('token-input').value);
  });
  byId('signout-button').addEventListener('click', signOut);
  window.addEventListener('hashchange', route);
  const token = getToken();
  if (token) signIn(token);
  else showSignin(SIGN_IN);
}

start();
