// A subject's posture (issue 13): the badge ("Lying (prone) 92%", red for lying, amber for
// crouching and crawling) and a stick figure in two views, inline SVG drawn from the five unit
// vectors a live position carries (the body's heading frame: x forward, y left, z up; trunk from
// the hip to the neck, thighs and shins pointing down the legs, index 0 left and 1 right).
//
// Front view: the frontal plane as seen facing the subject, screen x = y, screen up = z (its
// left leg on the viewer's right, as an operator facing a person sees it).
// Side view: screen x = x (forward to the right), screen up = z. Both drawn from the hip at the
// centre. The lines have stable ids (`figure-side-trunk`, ...) and the SVG carries
// data-posture, for the browser tests.

import { el } from './util.js';

const SVG_NS = 'http://www.w3.org/2000/svg';
const SIZE = 120; // px, each view
const UNIT = 50; // px per metre of the figure
const TRUNK_M = 0.55;
const THIGH_M = 0.45;
const SHIN_M = 0.45;
const HEAD_R_M = 0.11;
const HIP_HALF_M = 0.09;

const NAMES = {
  standing: 'Standing',
  walking: 'Walking',
  running: 'Running',
  crouching: 'Crouching',
  crawling: 'Crawling',
  lying_prone: 'Lying (prone)',
  lying_supine: 'Lying (supine)',
  lying_side: 'Lying (on the side)',
};

/** 'lying', 'low' (crouching, crawling) or 'upright'. */
export function postureLevel(name) {
  if (!name) return 'none';
  if (name.startsWith('lying')) return 'lying';
  if (name === 'crouching' || name === 'crawling') return 'low';
  return 'upright';
}

/** "Lying (prone) 92%". */
export function postureText(p) {
  if (!p || !p.posture) return 'No posture';
  const name = NAMES[p.posture] || p.posture;
  const c = Number(p.confidence);
  return Number.isFinite(c) ? `${name} ${Math.round(c * 100)}%` : name;
}

/** A badge element for the posture (empty and hidden without one). */
export function postureBadge(p, { small = false } = {}) {
  const b = el('span', { class: small ? 'posture-badge small' : 'posture-badge' });
  setPostureBadge(b, p);
  return b;
}

export function setPostureBadge(node, p, { stale = false } = {}) {
  const text = p ? postureText(p) + (stale ? ' (last known)' : '') : '';
  if (node.textContent !== text) node.textContent = text;
  node.hidden = !p;
  node.dataset.level = postureLevel(p && p.posture);
  node.dataset.posture = (p && p.posture) || '';
  node.classList.toggle('stale', !!stale);
}

function svg(tag, attrs = {}) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  return node;
}

/** One view: an <svg> with the trunk, head, thighs and shins. */
function view(name, title) {
  const root = svg('svg', {
    viewBox: `${-SIZE / 2} ${-SIZE / 2} ${SIZE} ${SIZE}`,
    width: SIZE,
    height: SIZE,
    class: `figure-view figure-${name}`,
    id: `figure-${name}`,
    role: 'img',
    'data-view': name,
    'data-posture': '',
  });
  const t = svg('title');
  t.textContent = title;
  root.append(t);
  root.append(svg('line', { class: 'figure-axis', x1: -SIZE / 2 + 6, y1: 0, x2: SIZE / 2 - 6, y2: 0 }));
  root.append(svg('line', { class: 'figure-axis', x1: 0, y1: -SIZE / 2 + 6, x2: 0, y2: SIZE / 2 - 6 }));
  const part = (cls, id) => svg('line', { class: `figure-part ${cls}`, id: `figure-${name}-${id}`, x1: 0, y1: 0, x2: 0, y2: 0 });
  for (const [cls, id] of [
    ['thigh left', 'thigh-left'],
    ['shin left', 'shin-left'],
    ['thigh right', 'thigh-right'],
    ['shin right', 'shin-right'],
    ['trunk', 'trunk'],
  ]) {
    root.append(part(cls, id));
  }
  root.append(svg('circle', { class: 'figure-head', id: `figure-${name}-head`, cx: 0, cy: 0, r: HEAD_R_M * UNIT }));
  root.append(svg('circle', { class: 'figure-hip', cx: 0, cy: 0, r: 2.5 }));
  const label = svg('text', { class: 'figure-label', x: -SIZE / 2 + 5, y: -SIZE / 2 + 13 });
  label.textContent = name === 'front' ? 'Front' : 'Side';
  root.append(label);
  return root;
}

/** The two views in a wrapper; update with updateFigure(node, posture). */
export function createFigure() {
  const box = el('div', { class: 'figure', dataset: { posture: '' } });
  box.append(view('front', 'Stick figure seen from the front'), view('side', 'Stick figure seen from the side'));
  return box;
}

function finite3(v) {
  return Array.isArray(v) && v.length === 3 && v.every(Number.isFinite);
}

/** Screen coordinates (px, y down) of a body-frame vector scaled to `len` metres. */
function project(name, v, len) {
  const sx = name === 'front' ? v[1] : v[0];
  return [sx * len * UNIT, -v[2] * len * UNIT];
}

function setLine(line, a, b) {
  const r = (v) => v.toFixed(2);
  line.setAttribute('x1', r(a[0]));
  line.setAttribute('y1', r(a[1]));
  line.setAttribute('x2', r(b[0]));
  line.setAttribute('y2', r(b[1]));
}

function drawView(root, name, f) {
  const get = (id) => root.querySelector(`#figure-${name}-${id}`);
  const hip = [0, 0];
  const neck = project(name, f.trunk, TRUNK_M);
  setLine(get('trunk'), hip, neck);
  const head = project(name, f.trunk, TRUNK_M + HEAD_R_M * 1.25);
  const h = get('head');
  h.setAttribute('cx', head[0].toFixed(2));
  h.setAttribute('cy', head[1].toFixed(2));
  ['left', 'right'].forEach((side, i) => {
    // The hip joints apart in the front view (at y = +-HIP_HALF_M, projected like the rest).
    const joint = name === 'front' ? [(i === 0 ? 1 : -1) * HIP_HALF_M * UNIT, 0] : hip;
    const t = project(name, f.thighs[i], THIGH_M);
    const knee = [joint[0] + t[0], joint[1] + t[1]];
    const s = project(name, f.shins[i], SHIN_M);
    setLine(get(`thigh-${side}`), joint, knee);
    setLine(get(`shin-${side}`), knee, [knee[0] + s[0], knee[1] + s[1]]);
  });
}

/** Draws `posture.figure` (or greys the figure out without one). */
export function updateFigure(box, posture, { stale = false } = {}) {
  const f = posture && posture.figure;
  const ok = f && finite3(f.trunk) && [0, 1].every((i) => finite3(f.thighs && f.thighs[i]) && finite3(f.shins && f.shins[i]));
  const name = ok ? posture.posture : '';
  box.dataset.posture = name;
  box.dataset.level = postureLevel(name);
  box.classList.toggle('empty', !ok);
  box.classList.toggle('stale', !!stale);
  for (const root of box.querySelectorAll('svg')) {
    root.setAttribute('data-posture', name);
    if (ok) drawView(root, root.getAttribute('data-view'), f);
  }
}
