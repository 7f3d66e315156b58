// Small DOM and formatting helpers shared by the views.

/** Creates an element: el('td', {class: 'num', dataset: {id: 3}}, 'text', child, ...). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === 'class') node.className = v;
    else if (k === 'dataset') Object.assign(node.dataset, v);
    else if (k === 'text') node.textContent = v;
    else if (k.startsWith('on') && typeof v === 'function') node.addEventListener(k.slice(2), v);
    else if (v === true) node.setAttribute(k, '');
    else node.setAttribute(k, String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

/** A number with `digits` decimals, or an em dash when it is missing or not finite. */
export function num(v, digits = 2) {
  return typeof v === 'number' && Number.isFinite(v) ? v.toFixed(digits) : '—';
}

function pad(n) {
  return String(n).padStart(2, '0');
}

/** Local wall-clock time HH:MM:SS of a Unix-milliseconds time. */
export function clock(ms) {
  const d = new Date(ms);
  return `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
}

/** Local date and time, YYYY-MM-DD HH:MM:SS, of a Unix-milliseconds time. */
export function dateTime(ms) {
  if (typeof ms !== 'number') return '—';
  const d = new Date(ms);
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ${clock(ms)}`;
}

/** Seconds as m:ss.s (or h:mm:ss). */
export function duration(s) {
  if (typeof s !== 'number' || !Number.isFinite(s)) return '—';
  const sign = s < 0 ? '-' : '';
  s = Math.abs(s);
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const sec = s % 60;
  if (h > 0) return `${sign}${h}:${pad(m)}:${pad(Math.floor(sec))}`;
  return `${sign}${m}:${sec.toFixed(1).padStart(4, '0')}`;
}

/** A distinct, stable colour per subject id. */
export function subjectColour(id, lightness = 42) {
  const hue = (Number(id) * 137.508 + 200) % 360;
  return `hsl(${hue.toFixed(1)} 72% ${lightness}%)`;
}

/** Shows a message in a status element (kind: '', 'ok', 'error', 'warn'); empty text hides it. */
export function say(node, text, kind = '') {
  node.textContent = text || '';
  node.hidden = !text;
  node.dataset.kind = kind;
}
