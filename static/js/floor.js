// The floor plan: a canvas in metres (world x to the right, y up; the service's frame is Z-up with
// x, y horizontal) with a grid, axis labels and a scale bar, pan by dragging and zoom with the
// wheel, and the drawing of tracks, fading trails, heading markers and uncertainty halos. Under the
// grid, a site's plan image at its scale and origin; over it, the site's zones (and a zone being
// drawn). The live view and the history replay both draw through it.

const NICE = [1, 2, 5];

/** The smallest 1-2-5 step of at least `v`. */
function niceAtLeast(v) {
  const p = Math.pow(10, Math.floor(Math.log10(v)));
  for (const m of NICE) if (m * p >= v - 1e-12) return m * p;
  return 10 * p;
}

/** The largest 1-2-5 step of at most `v`. */
function niceAtMost(v) {
  const p = Math.pow(10, Math.floor(Math.log10(v)));
  let best = p;
  for (const m of NICE) if (m * p <= v + 1e-12) best = m * p;
  return best;
}

function label(v, step) {
  const decimals = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  return `${v.toFixed(decimals)}`;
}

/** The outline of a novel estimate and the marks of novel intervals. */
export const NOVEL_COLOUR = '#f97316';

const MIN_SCALE = 0.2; // px per metre
const MAX_SCALE = 4000;

/**
 * A trail: the recent positions of one subject, in plain arrays (NaN entries break the line),
 * trimmed to `maxPoints`, keeping a point only once it is `minStep` metres (or `minDt` seconds)
 * from the last one kept.
 */
export class Trail {
  constructor({ maxPoints = 800, minStep = 0.03, minDt = 0.25 } = {}) {
    this.xs = [];
    this.ys = [];
    this.ts = [];
    this.maxPoints = maxPoints;
    this.minStep = minStep;
    this.minDt = minDt;
  }

  get length() {
    return this.xs.length;
  }

  /** Adds a position (sample time `t`); returns whether it was kept. */
  add(x, y, t) {
    const n = this.xs.length;
    if (n > 0) {
      const lx = this.xs[n - 1];
      const ly = this.ys[n - 1];
      if (!Number.isNaN(lx)) {
        const d = Math.hypot(x - lx, y - ly);
        // Too close to the last kept point: skip it (the trail's head is drawn to the marker).
        if (d < this.minStep && t - this.ts[n - 1] < this.minDt) return false;
      }
    }
    this.xs.push(x);
    this.ys.push(y);
    this.ts.push(t);
    if (this.xs.length > this.maxPoints * 1.5) {
      const cut = this.xs.length - this.maxPoints;
      this.xs.splice(0, cut);
      this.ys.splice(0, cut);
      this.ts.splice(0, cut);
    }
    return true;
  }

  /** Starts a new piece (after a jump: a new stream, a reconnect, skipped estimates). */
  break() {
    const n = this.xs.length;
    if (n > 0 && !Number.isNaN(this.xs[n - 1])) {
      this.xs.push(NaN);
      this.ys.push(NaN);
      this.ts.push(this.ts[n - 1]);
    }
  }

  clear() {
    this.xs.length = 0;
    this.ys.length = 0;
    this.ts.length = 0;
  }
}

export class FloorView {
  /**
   * `onChange()` is called after any change of the view (pan, zoom, resize); `onUserPan()` when
   * the user drags (the live view stops following then); `onTap(x, y, event)` (world metres) on a
   * click that did not drag; `onHover(x, y)` as the pointer moves over the canvas without a
   * button (null, null when it leaves).
   */
  constructor(canvas, { onChange = () => {}, onUserPan = () => {}, onTap = null, onHover = null, scale = 40 } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext('2d');
    this.scale = scale; // CSS pixels per metre
    this.cx = 0; // the world point at the centre of the canvas
    this.cy = 0;
    this.width = 0;
    this.height = 0;
    this.dpr = 1;
    this.dirty = true;
    this.onChange = onChange;
    this.onUserPan = onUserPan;
    this.onTap = onTap;
    this.onHover = onHover;
    this.drag = null;
    // The plan layer (setPlan) and whether the last frame drew it.
    this.plan = null;
    this.planDrawn = false;

    canvas.style.touchAction = 'none';
    canvas.addEventListener('pointerdown', (e) => {
      if (e.button !== 0) return;
      canvas.setPointerCapture(e.pointerId);
      this.drag = { id: e.pointerId, x: e.clientX, y: e.clientY, moved: false };
      canvas.classList.add('dragging');
    });
    canvas.addEventListener('pointermove', (e) => {
      if (!this.drag && this.onHover) {
        const r = canvas.getBoundingClientRect();
        this.onHover(...this.toWorld(e.clientX - r.left, e.clientY - r.top));
      }
      if (!this.drag || this.drag.id !== e.pointerId) return;
      const dx = e.clientX - this.drag.x;
      const dy = e.clientY - this.drag.y;
      if (!this.drag.moved && Math.hypot(dx, dy) < 3) return;
      this.drag.moved = true;
      this.drag.x = e.clientX;
      this.drag.y = e.clientY;
      this.cx -= dx / this.scale;
      this.cy += dy / this.scale;
      this.onUserPan();
      this.changed();
    });
    const end = (e) => {
      if (this.drag && this.drag.id === e.pointerId) {
        const tapped = !this.drag.moved && e.type === 'pointerup';
        this.drag = null;
        canvas.classList.remove('dragging');
        if (tapped && this.onTap) {
          const r = canvas.getBoundingClientRect();
          this.onTap(...this.toWorld(e.clientX - r.left, e.clientY - r.top), e);
        }
      }
    };
    canvas.addEventListener('pointerup', end);
    canvas.addEventListener('pointercancel', end);
    canvas.addEventListener('pointerleave', () => {
      if (this.onHover) this.onHover(null, null);
    });
    canvas.addEventListener(
      'wheel',
      (e) => {
        e.preventDefault();
        const unit = e.deltaMode === 1 ? 16 : e.deltaMode === 2 ? 400 : 1;
        const f = Math.exp(-e.deltaY * unit * 0.0015);
        const r = canvas.getBoundingClientRect();
        this.zoomAt(f, e.clientX - r.left, e.clientY - r.top);
      },
      { passive: false },
    );
    if (typeof ResizeObserver !== 'undefined') {
      new ResizeObserver(() => this.changed()).observe(canvas);
    }
  }

  changed() {
    this.dirty = true;
    this.onChange();
  }

  /** Zooms by `f` keeping the world point under (px, py) (CSS pixels in the canvas) in place. */
  zoomAt(f, px = this.width / 2, py = this.height / 2) {
    const [wx, wy] = this.toWorld(px, py);
    const s = Math.min(MAX_SCALE, Math.max(MIN_SCALE, this.scale * f));
    this.scale = s;
    this.cx = wx - (px - this.width / 2) / s;
    this.cy = wy + (py - this.height / 2) / s;
    this.changed();
  }

  centreOn(x, y) {
    if (x !== this.cx || y !== this.cy) {
      this.cx = x;
      this.cy = y;
      this.dirty = true;
    }
  }

  /** Fits the box (metres) into the view, with a margin; at least `minSpan` metres across. */
  fit(minX, maxX, minY, maxY, { margin = 0.12, minSpan = 6 } = {}) {
    if (![minX, maxX, minY, maxY].every(Number.isFinite)) return;
    this.measure();
    const w = Math.max(this.width, 100);
    const h = Math.max(this.height, 100);
    const spanX = Math.max(maxX - minX, minSpan);
    const spanY = Math.max(maxY - minY, minSpan);
    const s = Math.min((w * (1 - 2 * margin)) / spanX, (h * (1 - 2 * margin)) / spanY);
    this.scale = Math.min(MAX_SCALE, Math.max(MIN_SCALE, s));
    this.cx = (minX + maxX) / 2;
    this.cy = (minY + maxY) / 2;
    this.changed();
  }

  toScreen(x, y) {
    return [this.width / 2 + (x - this.cx) * this.scale, this.height / 2 - (y - this.cy) * this.scale];
  }

  toWorld(px, py) {
    return [this.cx + (px - this.width / 2) / this.scale, this.cy - (py - this.height / 2) / this.scale];
  }

  /** Reads the canvas size; sizes the backing store for the device pixel ratio. */
  measure() {
    const w = this.canvas.clientWidth;
    const h = this.canvas.clientHeight;
    const dpr = window.devicePixelRatio || 1;
    if (w !== this.width || h !== this.height || dpr !== this.dpr) {
      this.width = w;
      this.height = h;
      this.dpr = dpr;
      this.canvas.width = Math.max(1, Math.round(w * dpr));
      this.canvas.height = Math.max(1, Math.round(h * dpr));
    }
    return w > 0 && h > 0;
  }

  /** Starts a frame: clears and draws the grid. Returns false when the canvas is not shown. */
  begin() {
    if (!this.measure()) return false;
    const ctx = this.ctx;
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.fillStyle = '#fbfcfd';
    ctx.fillRect(0, 0, this.width, this.height);
    this.planDrawn = this.drawPlan();
    this.drawGrid(this.planDrawn);
    this.dirty = false;
    return true;
  }

  /**
   * The plan under the grid: `{image, scaleM, originPx: [col, row], widthPx, heightPx}` (an
   * image element or bitmap, decoded), or null for none. Plan pixel (col, row) is at world
   * x = (col - originCol) * scaleM, y = (originRow - row) * scaleM: image rows grow down, y up.
   */
  setPlan(plan) {
    if (plan === this.plan) return;
    this.plan = plan;
    this.changed();
  }

  /** The plan's extent in world metres {minX, maxX, minY, maxY}, or null without one. */
  planBounds() {
    const p = this.plan;
    if (!p) return null;
    const [oc, or] = p.originPx;
    return {
      minX: -oc * p.scaleM,
      maxX: (p.widthPx - oc) * p.scaleM,
      minY: (or - p.heightPx) * p.scaleM,
      maxY: or * p.scaleM,
    };
  }

  /** Draws the plan image; returns whether any of it was drawn. */
  drawPlan() {
    const p = this.plan;
    const b = this.planBounds();
    if (!p || !p.image || !b) return false;
    const [x0, y0] = this.toScreen(b.minX, b.maxY); // the image's top-left corner
    const w = (b.maxX - b.minX) * this.scale;
    const h = (b.maxY - b.minY) * this.scale;
    if (x0 > this.width || y0 > this.height || x0 + w < 0 || y0 + h < 0) return false;
    const ctx = this.ctx;
    ctx.save();
    // Smooth when shrunk, crisp pixels when zoomed far in (a plan's lines stay sharp).
    ctx.imageSmoothingEnabled = this.scale * p.scaleM < 4;
    ctx.drawImage(p.image, x0, y0, w, h);
    ctx.restore();
    return true;
  }

  /** Ends a frame: the scale bar and axis glyph on top. */
  end() {
    this.drawScaleBar();
    this.drawAxesGlyph();
  }

  /** The grid; over a plan its lines are translucent so the plan shows through. */
  drawGrid(overPlan = false) {
    const ctx = this.ctx;
    const { width: w, height: h, scale: s } = this;
    const major = niceAtLeast(90 / s);
    const mantissa = Math.round(major / Math.pow(10, Math.floor(Math.log10(major) + 1e-9)));
    const minor = mantissa === 2 ? major / 4 : major / 5;
    const [x0, y1] = this.toWorld(0, 0);
    const [x1, y0] = this.toWorld(w, h);

    const lines = (step, style, width) => {
      ctx.beginPath();
      for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
        const px = Math.round(w / 2 + (x - this.cx) * s) + 0.5;
        ctx.moveTo(px, 0);
        ctx.lineTo(px, h);
      }
      for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
        const py = Math.round(h / 2 - (y - this.cy) * s) + 0.5;
        ctx.moveTo(0, py);
        ctx.lineTo(w, py);
      }
      ctx.strokeStyle = style;
      ctx.lineWidth = width;
      ctx.stroke();
    };
    if (overPlan) {
      if (minor * s >= 8) lines(minor, 'rgba(100, 116, 139, 0.08)', 1);
      lines(major, 'rgba(100, 116, 139, 0.22)', 1);
    } else {
      if (minor * s >= 8) lines(minor, '#eef1f4', 1);
      lines(major, '#dde2e8', 1);
    }

    // The axes through the origin.
    ctx.beginPath();
    const [ox, oy] = this.toScreen(0, 0);
    if (ox >= 0 && ox <= w) {
      ctx.moveTo(Math.round(ox) + 0.5, 0);
      ctx.lineTo(Math.round(ox) + 0.5, h);
    }
    if (oy >= 0 && oy <= h) {
      ctx.moveTo(0, Math.round(oy) + 0.5);
      ctx.lineTo(w, Math.round(oy) + 0.5);
    }
    ctx.strokeStyle = overPlan ? 'rgba(100, 116, 139, 0.45)' : '#b9c2cc';
    ctx.lineWidth = 1;
    ctx.stroke();

    // Labels of the major lines along the bottom and left edges.
    ctx.font = '11px system-ui, -apple-system, "Segoe UI", Roboto, sans-serif';
    ctx.fillStyle = '#7a8591';
    ctx.textBaseline = 'bottom';
    ctx.textAlign = 'center';
    for (let x = Math.ceil(x0 / major) * major; x <= x1; x += major) {
      const px = w / 2 + (x - this.cx) * s;
      if (px < 40 || px > w - 20) continue;
      ctx.fillText(label(x + 0, major), px, h - 3);
    }
    ctx.textAlign = 'left';
    ctx.textBaseline = 'middle';
    for (let y = Math.ceil(y0 / major) * major; y <= y1; y += major) {
      const py = h / 2 - (y - this.cy) * s;
      if (py < 12 || py > h - 40) continue;
      ctx.fillText(label(y + 0, major), 4, py);
    }
  }

  drawScaleBar() {
    const ctx = this.ctx;
    const len = niceAtMost(140 / this.scale);
    const px = len * this.scale;
    const x = 18;
    const y = this.height - 26;
    ctx.save();
    ctx.fillStyle = 'rgba(255,255,255,0.85)';
    ctx.fillRect(x - 8, y - 20, px + 16, 30);
    ctx.strokeStyle = '#1f2a37';
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(x, y - 5);
    ctx.lineTo(x, y + 3);
    ctx.moveTo(x, y);
    ctx.lineTo(x + px, y);
    ctx.moveTo(x + px, y - 5);
    ctx.lineTo(x + px, y + 3);
    ctx.stroke();
    ctx.fillStyle = '#1f2a37';
    ctx.font = '600 11px system-ui, -apple-system, "Segoe UI", Roboto, sans-serif';
    ctx.textAlign = 'center';
    ctx.textBaseline = 'bottom';
    const text = len >= 1000 ? `${len / 1000} km` : len >= 1 ? `${len} m` : `${Math.round(len * 100)} cm`;
    ctx.fillText(text, x + px / 2, y - 6);
    ctx.restore();
  }

  drawAxesGlyph() {
    const ctx = this.ctx;
    const x = this.width - 44;
    const y = this.height - 14;
    ctx.save();
    ctx.strokeStyle = '#7a8591';
    ctx.fillStyle = '#7a8591';
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.moveTo(x, y);
    ctx.lineTo(x + 26, y);
    ctx.moveTo(x, y);
    ctx.lineTo(x, y - 26);
    ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(x + 30, y);
    ctx.lineTo(x + 24, y - 3);
    ctx.lineTo(x + 24, y + 3);
    ctx.moveTo(x, y - 30);
    ctx.lineTo(x - 3, y - 24);
    ctx.lineTo(x + 3, y - 24);
    ctx.fill();
    ctx.font = '10px system-ui, sans-serif';
    ctx.textBaseline = 'middle';
    ctx.textAlign = 'left';
    ctx.fillText('x', x + 33, y);
    ctx.textAlign = 'center';
    ctx.fillText('y', x, y - 37);
    ctx.restore();
  }

  /** A polyline through xs[from..to) (NaN breaks it). */
  polyline(xs, ys, from, to, { colour = '#334', width = 2, alpha = 1, dash = null } = {}) {
    if (to - from < 2) return;
    const ctx = this.ctx;
    const s = this.scale;
    const hw = this.width / 2;
    const hh = this.height / 2;
    const cx = this.cx;
    const cy = this.cy;
    ctx.beginPath();
    let pen = false;
    for (let i = from; i < to; i++) {
      const x = xs[i];
      if (Number.isNaN(x)) {
        pen = false;
        continue;
      }
      const px = hw + (x - cx) * s;
      const py = hh - (ys[i] - cy) * s;
      if (pen) ctx.lineTo(px, py);
      else {
        ctx.moveTo(px, py);
        pen = true;
      }
    }
    ctx.save();
    ctx.globalAlpha = alpha;
    ctx.strokeStyle = colour;
    ctx.lineWidth = width;
    ctx.lineJoin = 'round';
    ctx.lineCap = 'round';
    if (dash) ctx.setLineDash(dash);
    ctx.stroke();
    ctx.restore();
  }

  /** A trail fading from transparent (oldest) to solid (newest), ending at (headX, headY). */
  trail(trail, colour, { headX, headY, pieces = 6, width = 2.25 } = {}) {
    const n = trail.length;
    if (n < 1) return;
    const start = Math.max(0, n - trail.maxPoints);
    const count = n - start;
    const xs = trail.xs;
    const ys = trail.ys;
    for (let k = 0; k < pieces; k++) {
      const a = start + Math.floor((k * count) / pieces);
      const b = Math.min(n, start + Math.floor(((k + 1) * count) / pieces) + 1);
      const alpha = 0.06 + 0.8 * Math.pow((k + 1) / pieces, 1.6);
      this.polyline(xs, ys, a, b, { colour, width, alpha });
    }
    // The last piece, from the last kept point to the live position.
    if (headX !== undefined && !Number.isNaN(xs[n - 1])) {
      this.polyline([xs[n - 1], headX], [ys[n - 1], headY], 0, 2, { colour, width, alpha: 0.86 });
    }
  }

  /**
   * The uncertainty halo around an estimate: a translucent ellipse from the horizontal
   * covariance `cov` = [xx, xy, yy] (m^2), its semi-axes sqrt(2 lambda) along the covariance's
   * eigenvectors, so that their RMS is `sigma` = sqrt(xx + yy) (the radial RMS error) and an
   * isotropic covariance gives the circle of radius sigma. Without a usable covariance, the
   * circle of radius `sigma`. Returns what was drawn, in CSS pixels ({rPx: sigma * scale, aPx,
   * bPx, angle}), or null when there is no halo (sigma 0 or not a number) or it is off screen.
   */
  halo(x, y, sigma, cov, colour, { alpha = 0.16 } = {}) {
    if (!(sigma > 0) || !Number.isFinite(sigma)) return null;
    const s = this.scale;
    let a = sigma;
    let b = sigma;
    let angle = 0;
    if (Array.isArray(cov) && cov.length === 3 && cov.every(Number.isFinite) && cov[0] + cov[2] > 0) {
      const [xx, xy, yy] = cov;
      const mean = (xx + yy) / 2;
      const d = Math.hypot((xx - yy) / 2, xy);
      const l1 = mean + d;
      const l2 = Math.max(0, mean - d);
      // Scaled so that sqrt((a^2 + b^2) / 2) = sigma even when cov's trace and sigma differ
      // in the last bits.
      const k = sigma / Math.sqrt(l1 + l2);
      a = Math.sqrt(2 * l1) * k;
      b = Math.sqrt(2 * l2) * k;
      angle = 0.5 * Math.atan2(2 * xy, xx - yy);
    }
    const [px, py] = this.toScreen(x, y);
    const rPx = sigma * s;
    const drawn = { rPx, aPx: a * s, bPx: b * s, angle };
    const reach = Math.max(drawn.aPx, drawn.bPx);
    if (px < -reach || py < -reach || px > this.width + reach || py > this.height + reach) return null;
    const ctx = this.ctx;
    ctx.save();
    ctx.beginPath();
    // The screen's y points down: the world angle turns the other way.
    ctx.ellipse(px, py, Math.max(drawn.aPx, 0.5), Math.max(drawn.bPx, 0.5), -angle, 0, 2 * Math.PI);
    ctx.globalAlpha = alpha;
    ctx.fillStyle = colour;
    ctx.fill();
    ctx.globalAlpha = Math.min(1, alpha * 3);
    ctx.lineWidth = 1;
    ctx.strokeStyle = colour;
    ctx.stroke();
    ctx.restore();
    return drawn;
  }

  /**
   * A subject: a disc, an arrow along `heading` (radians from +x, counter-clockwise), a label.
   * `novel` outlines the disc in orange (the estimate's posture change is unlike training).
   */
  marker(x, y, heading, colour, text = '', { highlight = false, radius = 7, alpha = 1, novel = false, alarm = 0 } = {}) {
    const ctx = this.ctx;
    const [px, py] = this.toScreen(x, y);
    if (px < -60 || py < -60 || px > this.width + 60 || py > this.height + 60) return;
    ctx.save();
    if (alarm > 0) {
      // An unacknowledged alarm: a red ring that pulses (`alarm` is the pulse's phase, 0..1].
      ctx.beginPath();
      ctx.arc(px, py, radius + 9 + 8 * alarm, 0, 2 * Math.PI);
      ctx.lineWidth = 4;
      ctx.strokeStyle = `rgba(220, 38, 38, ${(0.95 - 0.6 * alarm).toFixed(3)})`;
      ctx.stroke();
    }
    ctx.globalAlpha = alpha;
    if (highlight) {
      ctx.beginPath();
      ctx.arc(px, py, radius + 7, 0, 2 * Math.PI);
      ctx.fillStyle = 'rgba(37, 99, 235, 0.12)';
      ctx.fill();
      ctx.lineWidth = 2;
      ctx.strokeStyle = '#2563eb';
      ctx.stroke();
    }
    if (Number.isFinite(heading)) {
      ctx.save();
      ctx.translate(px, py);
      ctx.rotate(-heading); // the screen's y points down
      ctx.beginPath();
      ctx.moveTo(radius + 11, 0);
      ctx.lineTo(radius - 1, -6);
      ctx.lineTo(radius - 1, 6);
      ctx.closePath();
      ctx.fillStyle = colour;
      ctx.strokeStyle = '#ffffff';
      ctx.lineWidth = 1.5;
      ctx.stroke();
      ctx.fill();
      ctx.restore();
    }
    ctx.beginPath();
    ctx.arc(px, py, radius, 0, 2 * Math.PI);
    ctx.fillStyle = colour;
    ctx.fill();
    ctx.lineWidth = novel ? 3 : 2;
    ctx.strokeStyle = novel ? NOVEL_COLOUR : '#ffffff';
    ctx.stroke();
    if (text) {
      ctx.font = '600 12px system-ui, -apple-system, "Segoe UI", Roboto, sans-serif';
      ctx.textAlign = 'left';
      ctx.textBaseline = 'bottom';
      ctx.lineWidth = 3;
      ctx.strokeStyle = 'rgba(255,255,255,0.9)';
      ctx.strokeText(text, px + radius + 4, py - radius);
      ctx.fillStyle = '#1f2a37';
      ctx.fillText(text, px + radius + 4, py - radius);
    }
    ctx.restore();
  }

  /** A small square (start and end of a track). */
  spot(x, y, colour, text = '') {
    const ctx = this.ctx;
    const [px, py] = this.toScreen(x, y);
    ctx.save();
    ctx.fillStyle = '#fff';
    ctx.strokeStyle = colour;
    ctx.lineWidth = 2;
    ctx.fillRect(px - 4, py - 4, 8, 8);
    ctx.strokeRect(px - 4, py - 4, 8, 8);
    if (text) {
      ctx.font = '11px system-ui, sans-serif';
      ctx.fillStyle = '#4b5563';
      ctx.textAlign = 'left';
      ctx.textBaseline = 'top';
      ctx.fillText(text, px + 6, py + 4);
    }
    ctx.restore();
  }

  /**
   * Zones: `[{id, name, polygon: [[x, y], ...]}]` filled lightly with their names; those whose id
   * is in `highlight` (someone is inside) filled strongly, the one whose id is `selected`
   * outlined in orange. Returns the ids drawn (on screen).
   */
  zones(zones, { highlight = new Set(), selected = null } = {}) {
    const drawn = [];
    const ctx = this.ctx;
    for (const z of zones) {
      const pts = (z.polygon || []).map(([x, y]) => this.toScreen(x, y));
      if (pts.length < 3) continue;
      const xs = pts.map((p) => p[0]);
      const ys = pts.map((p) => p[1]);
      if (Math.max(...xs) < 0 || Math.min(...xs) > this.width || Math.max(...ys) < 0 || Math.min(...ys) > this.height) continue;
      const hot = highlight.has(z.id);
      ctx.save();
      ctx.beginPath();
      pts.forEach(([px, py], i) => (i ? ctx.lineTo(px, py) : ctx.moveTo(px, py)));
      ctx.closePath();
      ctx.fillStyle = hot ? 'rgba(124, 58, 237, 0.26)' : 'rgba(37, 99, 235, 0.08)';
      ctx.fill();
      ctx.lineWidth = hot ? 3 : 1.5;
      ctx.strokeStyle = hot ? '#7c3aed' : 'rgba(37, 99, 235, 0.7)';
      if (!hot) ctx.setLineDash([6, 4]);
      ctx.stroke();
      ctx.setLineDash([]);
      if (z.id === selected) {
        ctx.lineWidth = 3;
        ctx.strokeStyle = '#ea580c';
        ctx.stroke();
      }
      // The name at the vertices' mean (inside for the convex and most other outlines).
      const cx = xs.reduce((a, b) => a + b, 0) / xs.length;
      const cy = ys.reduce((a, b) => a + b, 0) / ys.length;
      ctx.font = `${hot ? 700 : 600} 12px system-ui, -apple-system, "Segoe UI", Roboto, sans-serif`;
      ctx.textAlign = 'center';
      ctx.textBaseline = 'middle';
      ctx.lineWidth = 3;
      ctx.strokeStyle = 'rgba(255,255,255,0.9)';
      ctx.strokeText(z.name, cx, cy);
      ctx.fillStyle = hot ? '#5b21b6' : '#1e3a8a';
      ctx.fillText(z.name, cx, cy);
      ctx.restore();
      drawn.push(z.id);
    }
    return drawn;
  }

  /** A zone being drawn: its vertices (world [x, y]) and a rubber band to `hover` ([x, y]). */
  draft(points, hover = null) {
    if (!points.length && !hover) return;
    const ctx = this.ctx;
    const pts = points.map(([x, y]) => this.toScreen(x, y));
    ctx.save();
    if (pts.length) {
      ctx.beginPath();
      pts.forEach(([px, py], i) => (i ? ctx.lineTo(px, py) : ctx.moveTo(px, py)));
      if (hover) ctx.lineTo(...this.toScreen(hover[0], hover[1]));
      if (pts.length >= 2) ctx.closePath();
      ctx.fillStyle = 'rgba(234, 88, 12, 0.12)';
      if (pts.length >= 2) ctx.fill();
      ctx.setLineDash([5, 4]);
      ctx.lineWidth = 2;
      ctx.strokeStyle = '#ea580c';
      ctx.stroke();
      ctx.setLineDash([]);
    }
    for (const [px, py] of pts) {
      ctx.beginPath();
      ctx.arc(px, py, 5, 0, 2 * Math.PI);
      ctx.fillStyle = '#fff';
      ctx.fill();
      ctx.lineWidth = 2;
      ctx.strokeStyle = '#ea580c';
      ctx.stroke();
    }
    ctx.restore();
  }

  /** An alert's place: a diamond in the kind's colour with a short label. */
  alertMark(x, y, colour, text = '') {
    const ctx = this.ctx;
    const [px, py] = this.toScreen(x, y);
    if (px < -20 || py < -20 || px > this.width + 20 || py > this.height + 20) return;
    ctx.save();
    ctx.beginPath();
    ctx.moveTo(px, py - 8);
    ctx.lineTo(px + 8, py);
    ctx.lineTo(px, py + 8);
    ctx.lineTo(px - 8, py);
    ctx.closePath();
    ctx.fillStyle = colour;
    ctx.fill();
    ctx.lineWidth = 2;
    ctx.strokeStyle = '#fff';
    ctx.stroke();
    if (text) {
      ctx.font = '600 11px system-ui, -apple-system, "Segoe UI", Roboto, sans-serif';
      ctx.textAlign = 'left';
      ctx.textBaseline = 'middle';
      ctx.lineWidth = 3;
      ctx.strokeStyle = 'rgba(255,255,255,0.9)';
      ctx.strokeText(text, px + 11, py);
      ctx.fillStyle = colour;
      ctx.fillText(text, px + 11, py);
    }
    ctx.restore();
  }

  /** A text line in the top-left corner (for "no data" and the like). */
  note(text) {
    const ctx = this.ctx;
    ctx.save();
    ctx.font = '13px system-ui, -apple-system, "Segoe UI", Roboto, sans-serif';
    ctx.fillStyle = '#6b7280';
    ctx.textAlign = 'center';
    ctx.textBaseline = 'middle';
    ctx.fillText(text, this.width / 2, this.height / 2);
    ctx.restore();
  }
}
