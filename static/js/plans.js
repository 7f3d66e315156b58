// Sites for the maps (issue 13): the list of sites (cached, shared by the views), the site and
// floor last chosen (kept in localStorage, the same on the live and history views), the plan
// images (GET /sites/{id}/plan needs the bearer header, so: fetch, object URL, decoded Image)
// and which floor a height is on. A SitePicker is a site <select>, a floor <select> and a legend
// of one view.
//
// Floors are height bands of the map frame: a subject is on the floor whose
// [base_m, base_m + height_m) holds its z. Plan pixel (col, row) is at map
// x = (col - origin_col) * scale_m, y = (origin_row - row) * scale_m (rows grow down, y up).

import { api, apiBlob } from './api.js';
import { el } from './util.js';

const SITE_KEY = 'posetrack.site';
const FLOOR_KEY = 'posetrack.floor';

let sites = [];
let loaded = null;
const listeners = new Set();
/** site id -> {key, state: 'loading' | 'ready' | 'error', plan, url, error} */
const plans = new Map();

/** The sites (cached; `force` fetches again). */
export async function loadSites(force = false) {
  if (!loaded || force) {
    loaded = api('/sites', { quiet: true }).then(
      (list) => {
        sites = list || [];
        notify();
        return sites;
      },
      (err) => {
        loaded = null;
        throw err;
      },
    );
  }
  return loaded;
}

function notify() {
  for (const fn of listeners) fn(sites);
}

export function cachedSites() {
  return sites;
}

export function siteById(id) {
  return sites.find((s) => s.id === Number(id)) || null;
}

/** A site as the server now has it (after a change): replaces the cached one. */
export function replaceSite(site) {
  const i = sites.findIndex((s) => s.id === site.id);
  if (i >= 0) sites[i] = site;
  else sites.push(site);
  notify();
}

export function removeSite(id) {
  sites = sites.filter((s) => s.id !== Number(id));
  notify();
}

/** Calls `fn(sites)` after every change of the list. */
export function onSites(fn) {
  listeners.add(fn);
}

export function forgetSites() {
  sites = [];
  loaded = null;
  for (const p of plans.values()) if (p.url) URL.revokeObjectURL(p.url);
  plans.clear();
}

/** The index of the floor of `site` holding height `z`, or -1. */
export function floorIndexOf(site, z) {
  if (!site || !Number.isFinite(z)) return -1;
  return site.floors.findIndex((f) => z >= f.base_m && z < f.base_m + f.height_m);
}

function planKey(site) {
  const p = site.plan;
  return p ? `${site.updated_at}:${p.media_type}:${p.width_px}x${p.height_px}` : '';
}

/**
 * The plan of `site` for FloorView.setPlan, or null (none, or not loaded yet: `onReady()` is
 * called once it is). The entry's `state` says which.
 */
export function planOf(site, onReady = () => {}) {
  if (!site || !site.plan) return { state: 'none', plan: null };
  const key = planKey(site);
  let entry = plans.get(site.id);
  if (entry && entry.key === key) {
    if (entry.state === 'loading') entry.waiting.add(onReady);
    return entry;
  }
  if (entry && entry.url) URL.revokeObjectURL(entry.url);
  entry = { key, state: 'loading', plan: null, url: null, error: null, waiting: new Set([onReady]) };
  plans.set(site.id, entry);
  const mine = entry;
  loadPlan(site).then(
    ({ image, url }) => {
      if (plans.get(site.id) !== mine) {
        URL.revokeObjectURL(url);
        return;
      }
      mine.url = url;
      mine.plan = {
        image,
        scaleM: site.scale_m,
        originPx: site.origin_px,
        widthPx: site.plan.width_px,
        heightPx: site.plan.height_px,
      };
      mine.state = 'ready';
      for (const fn of mine.waiting) fn();
      mine.waiting.clear();
    },
    (err) => {
      mine.state = 'error';
      mine.error = err.message || String(err);
      for (const fn of mine.waiting) fn();
      mine.waiting.clear();
    },
  );
  return entry;
}

async function loadPlan(site) {
  const blob = await apiBlob(site.plan.url.replace(/^\/api\/v1/, ''));
  const url = URL.createObjectURL(blob);
  const image = new Image();
  image.decoding = 'async';
  image.src = url;
  try {
    await image.decode();
  } catch (err) {
    URL.revokeObjectURL(url);
    throw new Error(`the plan image could not be decoded (${site.plan.media_type})`);
  }
  return { image, url };
}

function write(key, v) {
  try {
    if (v === null || v === undefined) localStorage.removeItem(key);
    else localStorage.setItem(key, String(v));
  } catch {
    // private mode: not kept
  }
}

/**
 * A view's site and floor choice: `siteSelect` and `floorSelect` (<select>s, hidden while there
 * are no sites), `legend` (a node saying how other floors are shown), `onChange()` after a
 * choice or once the plan has loaded.
 */
export class SitePicker {
  constructor({ siteSelect, floorSelect, legend, box = null, onChange = () => {}, otherFloors = 'faded' }) {
    this.siteSelect = siteSelect;
    this.floorSelect = floorSelect;
    this.legend = legend;
    this.box = box;
    this.onChange = onChange;
    this.otherFloors = otherFloors;
    siteSelect.addEventListener('change', () => {
      write(SITE_KEY, siteSelect.value || 'none');
      write(FLOOR_KEY, null);
      this.fillFloors(true);
      this.onChange('site');
    });
    floorSelect.addEventListener('change', () => {
      write(FLOOR_KEY, floorSelect.value);
      this.updateLegend();
      this.onChange('floor');
    });
    onSites(() => this.fill());
  }

  /** Fills the selects from the cached sites and the stored choice. */
  fill() {
    const list = cachedSites();
    const stored = (() => {
      try {
        return localStorage.getItem(SITE_KEY);
      } catch {
        return null;
      }
    })();
    const before = this.siteSelect.value;
    const opts = [el('option', { value: '' }, 'No site plan')];
    for (const s of list) opts.push(el('option', { value: s.id }, s.name));
    this.siteSelect.replaceChildren(...opts);
    let want = before || stored;
    if (want === 'none') want = '';
    else if (!want || !siteById(want)) want = list.length ? String(list[0].id) : '';
    this.siteSelect.value = want;
    if (this.box) this.box.hidden = !list.length;
    this.fillFloors();
  }

  /** Fills the floor <select>: the site's floors and "All floors" (the default). */
  fillFloors(reset = false) {
    const site = this.site;
    const before = reset ? '' : this.floorSelect.value;
    const opts = [el('option', { value: 'all' }, 'All floors')];
    if (site) site.floors.forEach((f, i) => opts.push(el('option', { value: i }, f.name)));
    this.floorSelect.replaceChildren(...opts);
    const valid = (v) => v === 'all' || (site && /^\d+$/.test(v) && Number(v) < site.floors.length);
    let stored = null;
    try {
      stored = localStorage.getItem(FLOOR_KEY);
    } catch {
      stored = null;
    }
    this.floorSelect.value = valid(before) ? before : valid(stored) ? stored : 'all';
    this.floorSelect.disabled = !site;
    this.floorSelect.hidden = !site;
    this.updateLegend();
  }

  updateLegend() {
    if (!this.legend) return;
    const site = this.site;
    const f = this.floor;
    let text = '';
    if (site && f !== null) {
      const fl = site.floors[f];
      text = `${fl.name}: z ${fl.base_m} to ${fl.base_m + fl.height_m} m · subjects on other floors ${this.otherFloors}`;
    } else if (site) {
      text = `${site.name}: every floor shown`;
    }
    this.legend.textContent = text;
    this.legend.hidden = !text;
  }

  /** The chosen site, or null. */
  get site() {
    return siteById(this.siteSelect.value);
  }

  /** The chosen floor's index, or null for all floors. */
  get floor() {
    const site = this.site;
    const v = this.floorSelect.value;
    if (!site || v === '' || v === 'all') return null;
    const i = Number(v);
    return i >= 0 && i < site.floors.length ? i : null;
  }

  /** The plan entry ({state, plan}) of the chosen site; onChange('plan') once it has loaded. */
  planEntry() {
    return planOf(this.site, () => this.onChange('plan'));
  }

  /** The zones to draw: the chosen floor's, or every zone with all floors. */
  zones() {
    const site = this.site;
    if (!site) return [];
    const f = this.floor;
    return f === null ? site.zones : site.zones.filter((z) => z.floor === f);
  }

  /** Whether height `z` is on the chosen floor (always, without a floor chosen). */
  onFloor(z) {
    const f = this.floor;
    // A position without a height (a track result) is on every floor.
    return f === null || !Number.isFinite(z) || floorIndexOf(this.site, z) === f;
  }

  /** The floor's name for a height, or ''. */
  floorName(z) {
    const site = this.site;
    const i = floorIndexOf(site, z);
    return i >= 0 ? site.floors[i].name : '';
  }
}
