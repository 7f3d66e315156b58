// The posetrack HTTP API: bearer-token fetches that turn error bodies into ApiError, the token in
// localStorage, and WebSocket URLs (browsers cannot set headers there, so the token goes in ?token=).

const TOKEN_KEY = 'posetrack.token';
const BASE = '/api/v1';

export function getToken() {
  try {
    return localStorage.getItem(TOKEN_KEY) || '';
  } catch {
    return '';
  }
}

export function setToken(token) {
  localStorage.setItem(TOKEN_KEY, token);
}

export function clearToken() {
  localStorage.removeItem(TOKEN_KEY);
}

/** An error response: `status`, and the server's `{error: {code, message, details}}`. */
export class ApiError extends Error {
  constructor(status, body, text) {
    const e = body && typeof body === 'object' && body.error ? body.error : null;
    super(e && e.message ? e.message : (text || `HTTP ${status}`));
    this.name = 'ApiError';
    this.status = status;
    this.code = e ? e.code : null;
    this.details = (e && e.details) || {};
    this.body = body;
  }
}

let authHandler = null;

/** Called with the ApiError of every 401 and 403 (sign-in and permission messages). */
export function onAuthError(fn) {
  authHandler = fn;
}

/**
 * One API call. `path` is below /api/v1. Options: `method`, `json` (a body to send as JSON),
 * `form` (a FormData, sent as multipart/form-data), `body` with `contentType` (raw bytes: a Blob or
 * File, e.g. a plan image), `query` (an object; null, undefined and '' values are left out),
 * `quiet` (do not report 401/403 to the auth handler).
 * Resolves with the parsed JSON (or null for an empty body); rejects with ApiError.
 */
export async function api(path, opts = {}) {
  const { method = 'GET', json, form, body: raw, contentType, query, quiet = false, signal } = opts;
  const url = new URL(BASE + path, location.origin);
  if (query) {
    for (const [k, v] of Object.entries(query)) {
      if (v !== null && v !== undefined && v !== '') url.searchParams.set(k, String(v));
    }
  }
  const headers = { Accept: 'application/json' };
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  let body;
  if (json !== undefined) {
    headers['Content-Type'] = 'application/json';
    body = JSON.stringify(json);
  } else if (form) {
    body = form; // the browser sets the multipart boundary
  } else if (raw !== undefined) {
    if (contentType) headers['Content-Type'] = contentType;
    body = raw;
  }
  const res = await fetch(url, { method, headers, body, signal });
  const text = await res.text();
  let data = null;
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = null;
    }
  }
  if (!res.ok) {
    const err = new ApiError(res.status, data, text);
    if (!quiet && (res.status === 401 || res.status === 403) && authHandler) authHandler(err);
    throw err;
  }
  return data;
}

/**
 * A binary resource below /api/v1 (a site's plan image) as a Blob. The bearer token goes in the
 * header: only WebSocket routes take ?token=, so an <img src> cannot load it directly.
 */
export async function apiBlob(path, { quiet = true, signal } = {}) {
  const headers = {};
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  const res = await fetch(new URL(BASE + path, location.origin), { headers, signal });
  if (!res.ok) {
    const text = await res.text();
    let data = null;
    try {
      data = JSON.parse(text);
    } catch {
      data = null;
    }
    const err = new ApiError(res.status, data, text);
    if (!quiet && (res.status === 401 || res.status === 403) && authHandler) authHandler(err);
    throw err;
  }
  return res.blob();
}

/** The ws:// (or wss://) URL of a WebSocket route below /api/v1, with the token as ?token=. */
export function wsUrl(path, params = {}) {
  const url = new URL(BASE + path, location.origin);
  url.protocol = location.protocol === 'https:' ? 'wss:' : 'ws:';
  for (const [k, v] of Object.entries(params)) {
    if (v !== null && v !== undefined && v !== '') url.searchParams.set(k, String(v));
  }
  const token = getToken();
  if (token) url.searchParams.set('token', token);
  return url.href;
}

let roleCache = { token: null, promise: null };

/**
 * The signed-in token as `GET /tokens/self` states it: `{id, role, label, subjects}` (role
 * 'admin', 'analyst', 'operator' or 'gateway'). Cached per token; a failed lookup is not.
 */
export function tokenSelf() {
  const token = getToken();
  if (roleCache.token === token && roleCache.promise) return roleCache.promise;
  const promise = api('/tokens/self', { quiet: true });
  roleCache = { token, promise };
  promise.catch(() => {
    roleCache = { token: null, promise: null };
  });
  return promise;
}

/** The signed-in token's role ('unknown' when the server cannot be asked). */
export function tokenRole() {
  return tokenSelf().then(
    (me) => me.role,
    () => 'unknown',
  );
}

/** Whether a role may change sites and zones. */
export function canEditSites(role) {
  return role === 'admin' || role === 'analyst';
}

/** The roles named in a 403 message ("... it needs admin or analyst"), else `fallback`. */
export function neededRole(err, fallback = '') {
  const m = /needs? (?:the )?([a-z ,]+?)(?: role)?\.?$/i.exec(err.message || '');
  return m ? m[1] : fallback;
}
