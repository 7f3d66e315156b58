// Zones on the live view's map (issue 13): the list of the chosen site's zones on the chosen
// floor, selecting one (in the list or by clicking inside it on the map), and for admin and
// analyst tokens drawing a new one (click its corners on the map, double-click or Finish,
// name it, Save: POST /sites/{id}/zones), renaming (PUT) and deleting (DELETE) one. The
// server's errors (400 with details.field) are shown under the panel.

import { api } from './api.js';
import { el } from './util.js';
import { replaceSite } from './plans.js';
import { probe } from './probe.js';

const CLOSE_PX = 8; // a click this near the first corner closes the outline; near the last: ignored
const CONFIRM_MS = 4000;

function inside(poly, x, y) {
  let hit = false;
  for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
    const [xi, yi] = poly[i];
    const [xj, yj] = poly[j];
    if (yi > y !== yj > y && x < ((xj - xi) * (y - yi)) / (yj - yi) + xi) hit = !hit;
  }
  return hit;
}

function errorText(err) {
  const field = err.details && err.details.field;
  return field ? `${err.message} (field ${field})` : err.message;
}

export class ZoneEditor {
  /** `picker` (SitePicker), `view` (FloorView), `onChange()` when the map must be drawn again. */
  constructor({ picker, view, onChange }) {
    this.picker = picker;
    this.view = view;
    this.onChange = onChange;
    this.canWrite = false;
    this.points = null; // the outline being drawn (world [x, y]), or null
    this.hover = null;
    this.naming = false;
    this.selected = null; // zone id
    this.$ = {};
    for (const [k, id] of Object.entries({
      panel: 'zone-panel',
      title: 'zone-title',
      list: 'zone-list',
      tools: 'zone-tools',
      draw: 'zone-draw',
      drawing: 'zone-drawing',
      finish: 'zone-finish',
      cancel: 'zone-cancel',
      form: 'zone-form',
      name: 'zone-name',
      save: 'zone-save',
      formCancel: 'zone-form-cancel',
      error: 'zone-error',
      hint: 'zone-hint',
    })) {
      this.$[k] = document.getElementById(id);
    }
    const $ = this.$;
    $.draw.addEventListener('click', () => this.start());
    $.finish.addEventListener('click', () => this.finish());
    $.cancel.addEventListener('click', () => this.cancel());
    $.formCancel.addEventListener('click', () => this.cancel());
    $.form.addEventListener('submit', (e) => {
      e.preventDefault();
      this.save();
    });
    view.canvas.addEventListener('dblclick', (e) => {
      if (this.points) {
        e.preventDefault();
        this.finish();
      }
    });
    document.addEventListener('keydown', (e) => {
      if (e.key === 'Escape' && (this.points || this.naming)) this.cancel();
    });
    this.refresh();
  }

  setCanWrite(on) {
    this.canWrite = !!on;
    if (!on && (this.points || this.naming)) this.cancel();
    this.refresh();
  }

  get busy() {
    return !!this.points || this.naming;
  }

  /** Re-renders the panel (after a site, floor or zone change). */
  refresh() {
    const $ = this.$;
    const site = this.picker.site;
    $.panel.hidden = !site;
    if (!site) {
      if (this.busy) this.cancel();
      this.publish();
      return;
    }
    const floor = this.picker.floor;
    $.title.textContent = floor === null ? 'Zones · all floors' : `Zones · ${site.floors[floor].name}`;
    const zones = this.picker.zones();
    if (this.selected !== null && !zones.some((z) => z.id === this.selected)) this.selected = null;
    const items = zones.map((z) => this.item(site, z));
    if (!items.length) items.push(el('li', { class: 'empty' }, floor === null ? 'No zones yet.' : 'No zones on this floor.'));
    $.list.replaceChildren(...items);
    $.tools.hidden = !this.canWrite;
    $.draw.disabled = floor === null || this.busy;
    $.draw.title = floor === null ? 'Choose a floor first: a zone lies on one floor' : 'Click the corners of the zone on the map';
    $.drawing.hidden = !this.points;
    $.finish.disabled = !this.points || this.points.length < 3;
    $.form.hidden = !this.naming;
    if (this.points) {
      const n = this.points.length;
      $.hint.textContent = `${n} corner${n === 1 ? '' : 's'}: click the map for more; double-click, click the first corner or Finish to close (Esc cancels).`;
    }
    this.publish();
  }

  item(site, z) {
    const li = el('li', { class: 'zone-item', dataset: { zoneId: z.id, zoneName: z.name } });
    li.classList.toggle('selected', z.id === this.selected);
    const name = el('button', { type: 'button', class: 'link zone-name', 'aria-pressed': String(z.id === this.selected) }, z.name);
    name.addEventListener('click', () => this.select(z.id === this.selected ? null : z.id));
    li.append(name, el('span', { class: 'muted' }, ` ${site.floors[z.floor] ? site.floors[z.floor].name : `floor ${z.floor}`}`));
    if (this.canWrite) {
      const rename = el('button', { type: 'button', class: 'small ghost zone-rename' }, 'Rename');
      rename.addEventListener('click', () => this.renameForm(li, site, z));
      const del = el('button', { type: 'button', class: 'small ghost zone-delete' }, 'Delete');
      del.addEventListener('click', () => this.remove(del, site, z));
      li.append(el('span', { class: 'zone-actions' }, rename, del));
    }
    return li;
  }

  select(id) {
    this.selected = id;
    this.refresh();
    this.onChange();
  }

  say(text) {
    this.$.error.textContent = text || '';
    this.$.error.hidden = !text;
  }

  start() {
    if (this.picker.floor === null) return;
    this.say('');
    this.points = [];
    this.hover = null;
    this.naming = false;
    this.selected = null;
    this.view.canvas.classList.add('drawing');
    this.refresh();
    this.onChange();
  }

  cancel() {
    this.points = null;
    this.hover = null;
    this.naming = false;
    this.view.canvas.classList.remove('drawing');
    this.$.name.value = '';
    this.refresh();
    this.onChange();
  }

  finish() {
    if (!this.points || this.points.length < 3) return;
    this.naming = true;
    this.pending = this.points;
    this.points = null;
    this.hover = null;
    this.view.canvas.classList.remove('drawing');
    this.refresh();
    this.$.name.focus();
    this.onChange();
  }

  /** A click on the map (world metres); true when it was the editor's. */
  tap(x, y) {
    if (this.points) {
      const pts = this.points;
      const px = (p) => this.view.toScreen(p[0], p[1]);
      const [sx, sy] = this.view.toScreen(x, y);
      const near = (p) => Math.hypot(px(p)[0] - sx, px(p)[1] - sy) <= CLOSE_PX;
      if (pts.length >= 3 && near(pts[0])) this.finish();
      else if (!pts.length || !near(pts[pts.length - 1])) pts.push([x, y]);
      this.refresh();
      this.onChange();
      return true;
    }
    if (this.naming) return true;
    // Select the zone under the click (the last drawn is on top).
    const zones = this.picker.zones();
    const hit = [...zones].reverse().find((z) => inside(z.polygon, x, y));
    if (hit || this.selected !== null) {
      this.select(hit ? hit.id : null);
      return !!hit;
    }
    return false;
  }

  /** The pointer over the map (null, null when it left). */
  move(x, y) {
    if (!this.points) return;
    this.hover = x === null ? null : [x, y];
    this.onChange();
  }

  /** Draws the outline being drawn (or named). */
  drawDraft() {
    if (this.points) this.view.draft(this.points, this.hover);
    else if (this.naming && this.pending) this.view.draft(this.pending, null);
  }

  async save() {
    const site = this.picker.site;
    const floor = this.picker.floor;
    const name = this.$.name.value.trim();
    if (!site || floor === null || !this.pending) return;
    if (!name) {
      this.say('Give the zone a name.');
      this.$.name.focus();
      return;
    }
    this.$.save.disabled = true;
    this.say('');
    const polygon = this.pending.map(([x, y]) => [Math.round(x * 1000) / 1000, Math.round(y * 1000) / 1000]);
    try {
      const z = await api(`/sites/${site.id}/zones`, { method: 'POST', json: { name, floor, polygon } });
      this.naming = false;
      this.pending = null;
      this.$.name.value = '';
      this.selected = z.id;
      await this.reload(site.id);
    } catch (err) {
      this.say(`The zone was not saved: ${errorText(err)}`);
    } finally {
      this.$.save.disabled = false;
      this.refresh();
      this.onChange();
    }
  }

  renameForm(li, site, z) {
    const input = el('input', { type: 'text', value: z.name, 'aria-label': `New name of ${z.name}`, class: 'zone-rename-input' });
    const form = el(
      'form',
      { class: 'zone-rename-form' },
      input,
      el('button', { type: 'submit', class: 'small primary' }, 'Save'),
      el('button', { type: 'button', class: 'small ghost' }, 'Cancel'),
    );
    form.querySelector('button[type="button"]').addEventListener('click', () => this.refresh());
    form.addEventListener('submit', async (e) => {
      e.preventDefault();
      const name = input.value.trim();
      if (!name || name === z.name) {
        this.refresh();
        return;
      }
      try {
        await api(`/sites/${site.id}/zones/${z.id}`, {
          method: 'PUT',
          json: { name, floor: z.floor, polygon: z.polygon },
        });
        this.say('');
        await this.reload(site.id);
      } catch (err) {
        this.say(`The zone was not renamed: ${errorText(err)}`);
      }
      this.refresh();
      this.onChange();
    });
    li.replaceChildren(form);
    input.focus();
    input.select();
  }

  /** Delete asks once more (the button says "Confirm delete" for a few seconds). */
  async remove(button, site, z) {
    if (button.dataset.confirm !== '1') {
      button.dataset.confirm = '1';
      button.textContent = 'Confirm delete';
      button.classList.add('danger');
      setTimeout(() => {
        if (button.isConnected && button.dataset.confirm === '1') {
          button.dataset.confirm = '';
          button.textContent = 'Delete';
          button.classList.remove('danger');
        }
      }, CONFIRM_MS);
      return;
    }
    button.disabled = true;
    try {
      await api(`/sites/${site.id}/zones/${z.id}`, { method: 'DELETE' });
      this.say('');
      if (this.selected === z.id) this.selected = null;
      await this.reload(site.id);
    } catch (err) {
      this.say(`The zone was not deleted: ${errorText(err)}`);
    }
    this.refresh();
    this.onChange();
  }

  async reload(siteId) {
    replaceSite(await api(`/sites/${siteId}`));
  }

  publish() {
    const site = this.picker.site;
    probe.zones = {
      siteId: site ? site.id : null,
      floor: this.picker.floor,
      listed: site ? this.picker.zones().map((z) => z.id) : [],
      drafting: this.points ? this.points.length : this.naming && this.pending ? this.pending.length : 0,
      naming: this.naming,
      selected: this.selected,
      canWrite: this.canWrite,
    };
  }
}
