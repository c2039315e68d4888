// The camera: which part of the room frame the canvas shows. Room-frame y goes
// up on screen (REP 103), so screen_from_room flips y.

/** Smallest and largest zoom, canvas pixels per metre. */
const MIN_SCALE = 2;
const MAX_SCALE = 4000;

export class Camera {
  constructor() {
    /** Room-frame point at the centre of the canvas, metres. */
    this.cx = 0;
    this.cy = 0;
    /** CSS pixels per metre. */
    this.scale = 80;
    /** Canvas size, CSS pixels. */
    this.width = 1;
    this.height = 1;
  }

  /** Room point (metres) → canvas point (CSS pixels). */
  toScreen(x, y) {
    return [this.width / 2 + (x - this.cx) * this.scale, this.height / 2 - (y - this.cy) * this.scale];
  }

  /** Canvas point (CSS pixels) → room point (metres). */
  toRoom(sx, sy) {
    return [this.cx + (sx - this.width / 2) / this.scale, this.cy - (sy - this.height / 2) / this.scale];
  }

  /** Shows the box [x0, x1] × [y0, y1] whole, with a margin of `margin` CSS pixels. */
  fit(x0, y0, x1, y1, margin = 40) {
    const w = Math.max(x1 - x0, 0.5);
    const h = Math.max(y1 - y0, 0.5);
    this.cx = (x0 + x1) / 2;
    this.cy = (y0 + y1) / 2;
    const sx = (this.width - 2 * margin) / w;
    const sy = (this.height - 2 * margin) / h;
    this.scale = clamp(Math.min(sx, sy), MIN_SCALE, MAX_SCALE);
  }

  /** Moves the view by a drag of (dx, dy) CSS pixels. */
  pan(dx, dy) {
    this.cx -= dx / this.scale;
    this.cy += dy / this.scale;
  }

  /** Zooms by `factor`, keeping the room point under canvas point (sx, sy) in place. */
  zoomAt(sx, sy, factor) {
    const [rx, ry] = this.toRoom(sx, sy);
    this.scale = clamp(this.scale * factor, MIN_SCALE, MAX_SCALE);
    this.cx = rx - (sx - this.width / 2) / this.scale;
    this.cy = ry + (sy - this.height / 2) / this.scale;
  }
}

export function clamp(v, lo, hi) {
  return Math.min(hi, Math.max(lo, v));
}
