// Box prompts drawn on the panorama: drag to draw, drag a box to move it, drag a corner
// handle to resize it, Delete or the x to remove it. A box is kept as its left edge x0,
// its width w, and its rows y0..y1, in panorama pixels; when x0 + w passes the right edge
// the box wraps across the seam, and it is sent as [x0, y0, x1, y1] with x1 < x0, the
// boxes.json convention of pipeline/io/boxes.py.

const MIN_SIZE = 3;  // pixels: a smaller drag is a click, not a box

const mod = (a, n) => ((a % n) + n) % n;

/** Instance name from a label: "double bed" -> "double_bed" (the label comes back from it). */
export function slug(label) {
  return label.trim().toLowerCase().replace(/[^a-z0-9]+/g, "_").replace(/^_+|_+$/g, "") || "object";
}

export class BoxEditor {
  constructor({ editor, img, list, labelInput }) {
    Object.assign(this, { editor, img, list, labelInput });
    this.boxes = [];
    this.selected = null;
    this.W = 0;
    this.H = 0;
    editor.addEventListener("pointerdown", (ev) => this.down(ev));
    editor.addEventListener("pointermove", (ev) => this.move(ev));
    editor.addEventListener("pointerup", (ev) => this.up(ev));
    editor.addEventListener("pointercancel", (ev) => this.up(ev));
    document.addEventListener("keydown", (ev) => {
      if ((ev.key === "Delete" || ev.key === "Backspace") && this.selected && !ev.target.closest("input")) {
        this.remove(this.selected);
        ev.preventDefault();
      }
    });
  }

  /** Show a panorama file; resolves when its size is known. Boxes drawn before are dropped. */
  load(file) {
    return new Promise((ok, fail) => {
      if (this.img.src) URL.revokeObjectURL(this.img.src);
      this.img.onload = () => { this.W = this.img.naturalWidth; this.H = this.img.naturalHeight; ok(); };
      this.img.onerror = () => fail(new Error("the browser cannot show this panorama (EXR?); boxes need a JPEG, PNG or WebP"));
      this.boxes = [];
      this.selected = null;
      this.render();
      this.img.src = URL.createObjectURL(file);
    });
  }

  /** The `boxes` form field: {instance: [x0, y0, x1, y1]}, names <label>_<k>. */
  toJSON() {
    const out = {}, count = {};
    for (const b of this.boxes) {
      const base = slug(b.label);
      const k = count[base] = (count[base] ?? -1) + 1;
      const x1 = b.x0 + b.w > this.W ? b.x0 + b.w - this.W : b.x0 + b.w;
      out[`${base}_${k}`] = [b.x0, b.y0, x1, b.y1].map((v) => Math.round(v * 100) / 100);
    }
    return out;
  }

  point(ev) {  // panorama pixels; x is not wrapped (a drag may pass the edges), y is clamped
    const r = this.img.getBoundingClientRect();
    const x = (ev.clientX - r.left) / r.width * this.W;
    const y = Math.min(Math.max((ev.clientY - r.top) / r.height * this.H, 0), this.H);
    return { x, y };
  }

  down(ev) {
    if (!this.W || ev.button !== 0 || ev.target.closest(".tag")) return;
    ev.preventDefault();
    const p = this.point(ev);
    const el = ev.target.closest("[data-box]");
    const box = el ? this.boxes[Number(el.dataset.box)] : null;
    const handle = ev.target.dataset.handle;
    if (box) this.select(box);
    this.drag = { p, box: box ? { ...box } : null, target: box,
                  mode: handle ?? (box ? "move" : "draw") };
    this.editor.setPointerCapture(ev.pointerId);
  }

  move(ev) {
    const d = this.drag;
    if (!d) return;
    const p = this.point(ev), dx = p.x - d.p.x, dy = p.y - d.p.y, W = this.W, H = this.H;
    if (d.mode === "draw") {
      const a = Math.min(d.p.x, p.x), w = Math.min(Math.abs(p.x - d.p.x), W);
      const y0 = Math.min(d.p.y, p.y), y1 = Math.max(d.p.y, p.y);
      if (!d.target) {
        if (w < MIN_SIZE || y1 - y0 < MIN_SIZE) return;
        d.target = { label: this.labelInput.value.trim() || "object" };
        this.boxes.push(d.target);
        this.select(d.target);
      }
      Object.assign(d.target, { x0: mod(a, W), w, y0, y1 });
    } else if (d.mode === "move") {
      const h = d.box.y1 - d.box.y0, y0 = Math.min(Math.max(d.box.y0 + dy, 0), H - h);
      Object.assign(d.target, { x0: mod(d.box.x0 + dx, W), y0, y1: y0 + h });
    } else if (d.mode === "nw") {
      const w = Math.min(Math.max(d.box.w - dx, MIN_SIZE), W);
      Object.assign(d.target, { x0: mod(d.box.x0 + d.box.w - w, W), w,
                                y0: Math.min(Math.max(d.box.y0 + dy, 0), d.box.y1 - MIN_SIZE) });
    } else if (d.mode === "se") {
      Object.assign(d.target, { w: Math.min(Math.max(d.box.w + dx, MIN_SIZE), W),
                                y1: Math.max(Math.min(d.box.y1 + dy, H), d.box.y0 + MIN_SIZE) });
    }
    this.render();
  }

  up(ev) {
    if (!this.drag) return;
    if (this.drag.mode === "draw" && !this.drag.target) this.select(null);  // a click on the panorama
    this.drag = null;
    this.render();
  }

  select(box) { this.selected = box; this.render(); }

  remove(box) {
    this.boxes = this.boxes.filter((b) => b !== box);
    if (this.selected === box) this.selected = null;
    this.render();
  }

  segments(b) {  // [[x0, x1], ...] within the panorama: two when the box wraps
    const end = b.x0 + b.w;
    return end <= this.W ? [[b.x0, end]] : [[b.x0, this.W], [0, end - this.W]];
  }

  render() {
    this.renderBoxes();
    this.renderList();
  }

  renderBoxes() {
    for (const el of this.editor.querySelectorAll(".box")) el.remove();
    const pct = (v, n) => `${(v / n) * 100}%`;
    this.boxes.forEach((b, i) => {
      const segs = this.segments(b);
      segs.forEach(([a, z], s) => {
        const el = document.createElement("div");
        el.className = "box" + (b === this.selected ? " selected" : "");
        el.dataset.box = i;
        Object.assign(el.style, { left: pct(a, this.W), width: pct(z - a, this.W), top: pct(b.y0, this.H),
                                  height: pct(b.y1 - b.y0, this.H) });
        if (s === 0) {
          el.insertAdjacentHTML("beforeend", '<span class="handle nw" data-handle="nw"></span>' +
            '<span class="tag"><span class="name"></span> <button type="button" title="delete">&times;</button></span>');
          el.querySelector(".name").textContent = b.label;
          el.querySelector("button").addEventListener("click", () => this.remove(b));
        }
        if (s === segs.length - 1) el.insertAdjacentHTML("beforeend", '<span class="handle se" data-handle="se"></span>');
        this.editor.append(el);
      });
    });
  }

  renderList() {
    const names = Object.keys(this.toJSON()), boxes = this.toJSON();
    this.list.replaceChildren(...this.boxes.map((b, i) => {
      const li = document.createElement("li");
      li.className = b === this.selected ? "selected" : "";
      li.innerHTML = '<input class="box-label" list="labels" size="20"> <code></code> <button type="button">delete</button>';
      const input = li.querySelector("input");
      input.value = b.label;
      input.addEventListener("change", () => { b.label = input.value.trim() || "object"; this.render(); });
      input.addEventListener("focus", () => { this.selected = b; this.renderBoxes(); });
      li.querySelector("code").textContent = `${names[i]} ${JSON.stringify(boxes[names[i]])}` +
        (b.x0 + b.w > this.W ? " (wraps across the seam)" : "");
      li.querySelector("button").addEventListener("click", () => this.remove(b));
      return li;
    }));
  }
}
