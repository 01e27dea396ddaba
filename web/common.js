// Shared by both pages: the token, API calls, small DOM helpers, and the frame-sheet player.
// Everything user-provided goes into the page through textContent, never innerHTML.

const TOKEN_KEY = "lorel.token";

export function takeTokenFromUrl(storageKey = TOKEN_KEY) {
  // Sign-in links carry the token in the fragment (#token=...), which never reaches the server or its logs.
  const m = location.hash.match(/(?:^#|&)token=([^&]+)/);
  if (m) {
    sessionStorage.setItem(storageKey, decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  return sessionStorage.getItem(storageKey);
}

export function setToken(token, storageKey = TOKEN_KEY) { sessionStorage.setItem(storageKey, token); }
export function clearToken(storageKey = TOKEN_KEY) { sessionStorage.removeItem(storageKey); }

export class ApiError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

export async function api(token, method, path, body, { retries = 1 } = {}) {
  const headers = { Accept: "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  for (let attempt = 0; ; attempt++) {
    let res;
    try {
      res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (err) {  // network blip: every write of the API is safe to repeat
      if (attempt < retries) { await sleep(400); continue; }
      throw new ApiError(0, "cannot reach the server; check your connection and try again");
    }
    if (res.status === 503 && attempt < retries) { await sleep(500); continue; }
    const text = await res.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch { data = null; }
    if (!res.ok) {
      const msg = data && typeof data.detail === "string" ? data.detail : (text || res.statusText);
      throw new ApiError(res.status, msg);
    }
    return data;
  }
}

export async function fetchImage(token, url) {
  const res = await fetch(url, { headers: { Authorization: `Bearer ${token}` } });
  if (!res.ok) throw new ApiError(res.status, `could not load the video (${res.status})`);
  return await createImageBitmap(await res.blob());
}

export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => [...root.querySelectorAll(sel)];

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c instanceof Node ? c : String(c));
  return e;
}

let toastTimer = null;
export function toast(message, kind = "info") {
  let t = $("#toast");
  if (!t) { t = el("div", { id: "toast", role: "status", "aria-live": "polite" }); document.body.append(t); }
  t.className = `toast ${kind}`;
  t.textContent = message;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => t.classList.add("hidden"), kind === "error" ? 6000 : 2500);
}

export const SPEEDS = [0.25, 0.5, 1, 2, 4];

// Plays an episode's PNG frame sheet (row = camera, column = frame) on one canvas per camera.
// Tiles are drawn with smoothing off at an integer scale, so 64x64 frames stay crisp and stepping is exact.
export class Player {
  constructor(container, { onFrame } = {}) {
    this.container = container;
    this.onFrame = onFrame || (() => {});
    this.sheet = null; this.canvases = [];
    this.frame = 0; this.playing = false; this.speed = 1; this.loop = true;
    this.fps = 8; this._acc = 0; this._last = null; this._raf = null;
  }

  async load(token, episode, maxWidth) {
    this.stop();
    this.episode = episode;
    this.fps = episode.playback_fps;
    this.sheet = await fetchImage(token, episode.frames_url);
    const n = episode.cameras.length, w = episode.frame_width, h = episode.frame_height;
    const room = Math.max(w * 2, Math.floor((maxWidth - 12 * (n - 1)) / n));
    this.scale = Math.max(2, Math.min(8, Math.floor(room / w)));
    this.container.replaceChildren();
    this.canvases = episode.cameras.map((cam) => {
      const c = el("canvas", { width: w * this.scale, height: h * this.scale, "aria-label": `camera ${cam}` });
      this.container.append(el("div", { class: "view" }, c, el("span", { class: "cam", text: cam })));
      return c;
    });
    this.seek(0);
  }

  get numFrames() { return this.episode ? this.episode.num_frames : 0; }

  draw() {
    const { frame_width: w, frame_height: h } = this.episode;
    this.canvases.forEach((c, v) => {
      const ctx = c.getContext("2d");
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(this.sheet, this.frame * w, v * h, w, h, 0, 0, c.width, c.height);
    });
    this.container.dataset.frame = String(this.frame);
    this.onFrame(this.frame, this);
  }

  seek(i) {
    if (!this.episode) return;
    this.frame = Math.max(0, Math.min(this.numFrames - 1, i));
    this.draw();
  }

  step(d) { this.pause(); this.seek(this.frame + d); }

  play() {
    if (!this.episode || this.playing) return;
    if (this.frame >= this.numFrames - 1) this.seek(0);
    this.playing = true; this._last = null; this._acc = 0;
    this._raf = requestAnimationFrame((t) => this._tick(t));
    this.onFrame(this.frame, this);
  }

  pause() {
    this.playing = false;
    if (this._raf) cancelAnimationFrame(this._raf);
    this._raf = null;
    this.onFrame(this.frame, this);
  }

  stop() { this.pause(); }
  toggle() { this.playing ? this.pause() : this.play(); }

  setSpeed(s) { this.speed = s; this.onFrame(this.frame, this); }
  faster(d) {
    const i = SPEEDS.indexOf(this.speed);
    this.setSpeed(SPEEDS[Math.max(0, Math.min(SPEEDS.length - 1, (i < 0 ? 2 : i) + d))]);
  }

  _tick(t) {
    if (!this.playing) return;
    if (this._last !== null) this._acc += t - this._last;
    this._last = t;
    const interval = 1000 / (this.fps * this.speed);
    while (this._acc >= interval) {
      this._acc -= interval;
      if (this.frame >= this.numFrames - 1) {
        if (!this.loop) { this.pause(); return; }
        this.frame = 0;
      } else this.frame += 1;
      this.draw();
    }
    this._raf = requestAnimationFrame((tt) => this._tick(tt));
  }
}

// Safe external URL (crowd platforms' return links): only http(s).
export function safeUrl(s) {
  try {
    const u = new URL(s, location.href);
    return u.protocol === "https:" || u.protocol === "http:" ? u : null;
  } catch { return null; }
}
