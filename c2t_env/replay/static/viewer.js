// The C2T replay viewer: draws one to four replays side by side, in sync, on 2D canvases.
// Data comes from the server beside it (c2t_env/replay/server.py); nothing else is loaded.
// The page reports its state in document.title and body[data-status] ("loading", "ready step N",
// "error: ..."), which the browser test reads.
"use strict";

const SPEED_COLOURS = [[0x6a, 0x1b, 0x9a], [0x1e, 0x88, 0xe5], [0x00, 0xbc, 0xd4]];
const FREE_SPEED = 14.0; // m/s drawn in the last colour
const LIGHT = { 0: "#ff1744", 1: "#00c853", 2: "#ffc400" };
const PHASE_COLOURS = ["#1b5e20", "#0d47a1", "#4a148c", "#bf360c", "#006064", "#827717",
  "#3e2723", "#263238", "#880e4f", "#33691e"];
const JAM_SPACING = 7.5; // m of lane per stopped vehicle
const MARK_STEPS = 5; // an event stays marked this many steps
const views = [];
let replays = [];
let position = 0; // the current step, relative to each replay's first step
let playing = false;
let lastFrame = null;
let failed = false;
const shared = { zoom: 1, panX: 0, panY: 0 };

function setStatus(text, state) {
  document.getElementById("status").textContent = text;
  document.body.dataset.status = state;
  document.title = "c2t replay: " + text;
}

function fail(message) {
  if (failed) return;
  failed = true;
  playing = false;
  setStatus("error: " + message, "error");
  for (const v of views) {
    const g = v.ctx;
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.fillStyle = "rgba(213, 0, 0, 0.85)";
    g.fillRect(0, 0, v.canvas.width, v.canvas.height);
    g.fillStyle = "#fff";
    g.font = "16px sans-serif";
    g.fillText("viewer error: " + message, 12, 40);
  }
}
window.onerror = (message, source, line) => fail(`${message} (${source}:${line})`);
window.addEventListener("unhandledrejection", (e) =>
  fail(String((e.reason && (e.reason.stack || e.reason.message)) || e.reason)));

async function getJSON(url) {
  const response = await fetch(url);
  if (!response.ok) throw new Error(`${url}: HTTP ${response.status} ${await response.text()}`);
  return response.json();
}

function offsets(counts) {
  const out = new Int32Array(counts.length + 1);
  for (let k = 0; k < counts.length; k++) out[k + 1] = out[k] + counts[k];
  return out;
}

function parseChunk(buffer) {
  const n = new DataView(buffer).getUint32(0, true);
  const meta = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, n)));
  const base = 4 + n;
  const types = { f4: Float32Array, i4: Int32Array, i2: Int16Array, i1: Int8Array };
  const chunk = { first: meta.first_step, n: meta.n_steps };
  for (const [name, kind, length, offset] of meta.arrays) {
    chunk[name] = new types[kind](buffer, base + offset, length);
  }
  chunk.vOff = offsets(chunk.n_vehicles);
  chunk.harshOff = offsets(chunk.harsh_count);
  chunk.redOff = offsets(chunk.red_count);
  chunk.ttcOff = offsets(chunk.ttc_count);
  return chunk;
}

function speedColour(speed) {
  const s = Math.max(0, Math.min(1, speed / FREE_SPEED)) * (SPEED_COLOURS.length - 1);
  const i = Math.min(Math.floor(s), SPEED_COLOURS.length - 2);
  const f = s - i;
  const a = SPEED_COLOURS[i], b = SPEED_COLOURS[i + 1];
  const c = [0, 1, 2].map((j) => Math.round(a[j] + (b[j] - a[j]) * f));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

// The part of a flat polyline [x0, y0, x1, y1, ...] within `length` m of its end, end first.
function tailOf(poly, length) {
  const out = [poly[poly.length - 2], poly[poly.length - 1]];
  let left = length;
  for (let i = poly.length - 4; i >= 0 && left > 0; i -= 2) {
    const ax = poly[i + 2], ay = poly[i + 3], bx = poly[i], by = poly[i + 1];
    const seg = Math.hypot(bx - ax, by - ay);
    if (seg >= left) {
      const f = left / seg;
      out.push(ax + (bx - ax) * f, ay + (by - ay) * f);
      return out;
    }
    out.push(bx, by);
    left -= seg;
  }
  return out;
}

function lowerBound(array, lo, hi, value) {
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (array[mid] < value) lo = mid + 1; else hi = mid;
  }
  return lo;
}

class View {
  constructor(index, info, network, records, parent) {
    this.index = index;
    this.info = info;
    this.net = network;
    this.chunks = new Map();
    this.pending = new Map();
    this.bySignal = network.signals.map(() => []);
    for (const r of records) this.bySignal[r.signal].push(r);
    this.root = document.createElement("div");
    this.root.className = "view";
    this.canvas = document.createElement("canvas");
    this.title = document.createElement("div");
    this.title.className = "title";
    const run = info.run || {};
    const who = run.policy ? `policy ${run.policy}` : `controller ${run.controller || "?"}`;
    this.title.textContent = `${info.name} · ${run.scenario || ""} · ${who}`;
    this.stats = document.createElement("div");
    this.stats.className = "stats";
    this.root.append(this.canvas, this.title, this.stats);
    parent.append(this.root);
    this.ctx = this.canvas.getContext("2d");
    this.hover = -1;
    this.canvas.addEventListener("mousemove", (e) => this.onHover(e));
    this.canvas.addEventListener("mouseleave", () => { this.hover = -1; hideTooltip(); });
  }

  resize() {
    const r = this.root.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    this.canvas.width = Math.max(1, Math.round(r.width * dpr));
    this.canvas.height = Math.max(1, Math.round(r.height * dpr));
    this.dpr = dpr;
    const [[x0, y0], [x1, y1]] = this.net.bounds;
    const margin = 20 * dpr;
    const w = this.canvas.width - 2 * margin, h = this.canvas.height - 2 * margin;
    this.fit = Math.min(w / Math.max(x1 - x0, 1), h / Math.max(y1 - y0, 1));
    this.cx = (x0 + x1) / 2;
    this.cy = (y0 + y1) / 2;
  }

  // world (m, y up) to canvas pixels
  get scale() { return this.fit * shared.zoom; }
  sx(x) { return this.canvas.width / 2 + (x - this.cx) * this.scale + shared.panX * this.dpr; }
  sy(y) { return this.canvas.height / 2 - (y - this.cy) * this.scale + shared.panY * this.dpr; }

  chunkIndex(step) {
    const chunks = this.info.chunks;
    const s = step + this.info.first_step;
    for (let i = 0; i < chunks.length; i++) {
      if (s >= chunks[i][0] && s < chunks[i][0] + chunks[i][1]) return i;
    }
    return -1;
  }

  load(i) {
    if (i < 0 || i >= this.info.chunks.length || this.chunks.has(i)) return null;
    if (!this.pending.has(i)) {
      const p = fetch(`/api/${this.index}/chunk/${i}`)
        .then((r) => { if (!r.ok) throw new Error(`chunk ${i}: HTTP ${r.status}`); return r.arrayBuffer(); })
        .then((buffer) => {
          this.chunks.set(i, parseChunk(buffer));
          this.pending.delete(i);
          if (this.chunks.size > 12) {
            for (const key of this.chunks.keys()) {
              if (Math.abs(key - i) > 2) { this.chunks.delete(key); break; }
            }
          }
          redraw();
        });
      this.pending.set(i, p);
    }
    return this.pending.get(i);
  }

  // Draw step `step` (relative); false while its chunk is loading.
  draw(step) {
    const clamped = Math.min(step, this.info.n_steps - 1);
    const ci = this.chunkIndex(clamped);
    const chunk = this.chunks.get(ci);
    this.load(ci + 1);
    if (!chunk) { this.load(ci); return false; }
    const k = clamped + this.info.first_step - chunk.first;
    const g = this.ctx;
    const net = this.net;
    const scale = this.scale;
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.fillStyle = "#fafaf7";
    g.fillRect(0, 0, this.canvas.width, this.canvas.height);
    g.lineCap = "butt";
    g.lineJoin = "round";
    // junctions
    g.fillStyle = "#d6d6d0";
    for (const outline of net.junctions) {
      g.beginPath();
      for (let i = 0; i < outline.length; i += 2) {
        const x = this.sx(outline[i]), y = this.sy(outline[i + 1]);
        if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
      }
      g.closePath();
      g.fill();
    }
    // lanes
    g.strokeStyle = "#a0a0a0";
    for (let lane = 0; lane < net.lanes.length; lane++) {
      this.strokePoly(net.lanes[lane], Math.max(net.lane_width[lane] * scale * 0.85, 1));
    }
    // queues, back from the stop line
    const nLanes = net.lanes.length;
    g.strokeStyle = "rgba(255, 152, 0, 0.9)";
    for (let lane = 0; lane < nLanes; lane++) {
      const stopped = chunk.stopped[k * nLanes + lane];
      if (stopped > 0) {
        const w = Math.max(net.lane_width[lane] * scale, 3);
        this.strokePoly(tailOf(net.lanes[lane], stopped * JAM_SPACING), w);
      }
    }
    // lights: the last metres of each signalled lane in its movement's colour
    const nLinks = chunk.light.length / chunk.n;
    const lightLength = Math.max(8, 6 / scale);
    for (let lane = 0; lane < nLanes; lane++) {
      const links = net.lane_roadlinks[lane];
      if (!links.length) continue;
      let state = 0;
      for (const rl of links) {
        const s = chunk.light[k * nLinks + rl];
        if (s === 1) { state = 1; break; }
        if (s === 2) state = 2;
      }
      g.strokeStyle = LIGHT[state];
      this.strokePoly(tailOf(net.lanes[lane], lightLength),
        Math.max(net.lane_width[lane] * scale, 3));
    }
    // signals: a disc in the phase's colour, an amber ring while changing
    const nSig = net.signals.length;
    for (let s = 0; s < nSig; s++) {
      const sig = net.signals[s];
      const phase = chunk.phase[k * nSig + s];
      const changing = chunk.mode[k * nSig + s] !== 0;
      const r = Math.max(sig.width * 0.45 * scale, 5);
      g.beginPath();
      g.arc(this.sx(sig.point[0]), this.sy(sig.point[1]), r, 0, 2 * Math.PI);
      g.fillStyle = PHASE_COLOURS[phase % PHASE_COLOURS.length];
      g.fill();
      g.lineWidth = changing ? 3 : 1.5;
      g.strokeStyle = changing ? "#ffab00" : "#ffffff";
      g.stroke();
      if (s === this.hover) {
        g.lineWidth = 2;
        g.strokeStyle = "#000";
        g.beginPath();
        g.arc(this.sx(sig.point[0]), this.sy(sig.point[1]), r + 4, 0, 2 * Math.PI);
        g.stroke();
      }
    }
    // vehicles
    const lo = chunk.vOff[k], hi = chunk.vOff[k + 1];
    for (let i = lo; i < hi; i++) {
      const v = chunk.vehicle[i];
      const len = Math.max(net.vehicle_length[v] * scale, 4);
      const wid = Math.max(net.vehicle_width[v] * scale, 2.5);
      const x = this.sx(chunk.x[i]), y = this.sy(chunk.y[i]);
      const h = -chunk.heading[i];
      g.setTransform(Math.cos(h), Math.sin(h), -Math.sin(h), Math.cos(h), x, y);
      g.fillStyle = speedColour(chunk.speed[i]);
      g.fillRect(-len, -wid / 2, len, wid); // the position is the front bumper
    }
    g.setTransform(1, 0, 0, 1, 0, 0);
    this.drawEvents(chunk, k, lo, hi);
    const st = chunk.stats.subarray(k * 5, k * 5 + 5);
    this.stats.textContent = `t ${st[0].toFixed(0)} s · running ${st[1]} · waiting ${st[2]} · ` +
      `finished ${st[3]} · ATT ${st[4].toFixed(1)} s`;
    return true;
  }

  strokePoly(poly, width) {
    const g = this.ctx;
    g.lineWidth = width;
    g.beginPath();
    g.moveTo(this.sx(poly[0]), this.sy(poly[1]));
    for (let i = 2; i < poly.length; i += 2) g.lineTo(this.sx(poly[i]), this.sy(poly[i + 1]));
    g.stroke();
  }

  // where vehicle v is at row k (or null): its rows are sorted by vehicle index
  locate(chunk, lo, hi, v) {
    const i = lowerBound(chunk.vehicle, lo, hi, v);
    return i < hi && chunk.vehicle[i] === v ? [this.sx(chunk.x[i]), this.sy(chunk.y[i])] : null;
  }

  drawEvents(chunk, k, lo, hi) {
    const g = this.ctx;
    g.lineWidth = 2;
    for (let back = Math.min(k, MARK_STEPS - 1); back >= 0; back--) {
      const j = k - back;
      g.strokeStyle = "#ff6d00";
      for (let e = chunk.harshOff[j]; e < chunk.harshOff[j + 1]; e++) {
        const p = this.locate(chunk, lo, hi, chunk.harsh[e]);
        if (p) { g.beginPath(); g.arc(p[0], p[1], 7, 0, 2 * Math.PI); g.stroke(); }
      }
      g.strokeStyle = "#d50000";
      for (let e = chunk.redOff[j]; e < chunk.redOff[j + 1]; e++) {
        const p = this.locate(chunk, lo, hi, chunk.red[e]);
        if (p) g.strokeRect(p[0] - 7, p[1] - 7, 14, 14);
      }
    }
    g.fillStyle = "#e040fb";
    g.strokeStyle = "#e040fb";
    for (let e = chunk.ttcOff[k]; e < chunk.ttcOff[k + 1]; e++) {
      const f = this.locate(chunk, lo, hi, chunk.ttc_follower[e]);
      const l = this.locate(chunk, lo, hi, chunk.ttc_leader[e]);
      if (!f) continue;
      g.beginPath(); g.arc(f[0], f[1], 4, 0, 2 * Math.PI); g.fill();
      if (l) { g.beginPath(); g.moveTo(f[0], f[1]); g.lineTo(l[0], l[1]); g.stroke(); }
    }
  }

  onHover(event) {
    const r = this.canvas.getBoundingClientRect();
    const px = (event.clientX - r.left) * this.dpr, py = (event.clientY - r.top) * this.dpr;
    let best = -1, bestD = 30 * this.dpr;
    this.net.signals.forEach((sig, s) => {
      const d = Math.hypot(this.sx(sig.point[0]) - px, this.sy(sig.point[1]) - py);
      if (d < bestD) { best = s; bestD = d; }
    });
    this.hover = best;
    if (best < 0) hideTooltip(); else showTooltip(this, best, event.clientX, event.clientY);
    redraw();
  }

  // the signal's last record at or before the current step
  lastRecord(signal) {
    const step = Math.min(position, this.info.n_steps - 1) + this.info.first_step;
    const list = this.bySignal[signal];
    let found = null;
    for (const r of list) { if (r.step <= step) found = r; else break; }
    return found;
  }
}

const STREAMS = ["c2t/reward", "c2t/r_ext_norm", "c2t/r_int_norm", "c2t/r_unsafe_norm",
  "c2t/score", "c2t/mask"];
const STREAM_COLOURS = ["#000", "#1e88e5", "#43a047", "#e53935", "#8e24aa", "#fb8c00"];

function fmt(value) {
  if (value === null || value === undefined) return "none";
  if (Array.isArray(value)) return value.map(fmt).join(" ");
  return typeof value === "number" ? (Number.isInteger(value) ? String(value) : value.toFixed(2)) : String(value);
}

function showTooltip(view, signal, x, y) {
  const tip = document.getElementById("tooltip");
  const sig = view.net.signals[signal];
  const rec = view.lastRecord(signal);
  tip.replaceChildren();
  const head = document.createElement("b");
  head.textContent = `${sig.id} (signal ${signal})`;
  tip.append(head);
  if (!rec) {
    tip.append(document.createElement("br"), "no decision yet");
  } else {
    const when = document.createElement("div");
    when.textContent = `decision at t = ${fmt(rec.record.time)} s`;
    const caption = document.createElement("div");
    caption.className = "caption";
    caption.textContent = rec.caption || Object.entries(rec.record)
      .filter(([k]) => k !== "signal").map(([k, v]) => `${k} ${fmt(v)}`).join("; ");
    tip.append(when, caption);
    if (rec.streams) {
      const table = document.createElement("table");
      for (const [k, v] of Object.entries(rec.streams)) {
        const row = table.insertRow();
        row.insertCell().textContent = k;
        row.insertCell().textContent = fmt(v);
      }
      tip.append(table, streamChart(view, signal));
    }
  }
  tip.hidden = false;
  const w = tip.offsetWidth, h = tip.offsetHeight;
  tip.style.left = `${Math.min(x + 14, window.innerWidth - w - 4)}px`;
  tip.style.top = `${Math.min(y + 14, window.innerHeight - h - 4)}px`;
}

// the signal's C2T streams over the episode, a line each, the current time marked
function streamChart(view, signal) {
  const canvas = document.createElement("canvas");
  canvas.width = 420; canvas.height = 90;
  const g = canvas.getContext("2d");
  const list = view.bySignal[signal].filter((r) => r.streams);
  const t1 = view.info.n_steps + view.info.first_step;
  let lo = Infinity, hi = -Infinity;
  for (const r of list) for (const k of STREAMS) {
    const v = r.streams[k];
    if (typeof v === "number") { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  }
  if (!(hi > lo)) { hi = lo + 1; }
  const X = (step) => 4 + (canvas.width - 8) * step / Math.max(t1, 1);
  const Y = (v) => canvas.height - 4 - (canvas.height - 8) * (v - lo) / (hi - lo);
  STREAMS.forEach((k, j) => {
    g.strokeStyle = STREAM_COLOURS[j];
    g.beginPath();
    list.forEach((r, i) => {
      const v = r.streams[k];
      if (typeof v !== "number") return;
      if (i === 0) g.moveTo(X(r.step), Y(v)); else g.lineTo(X(r.step), Y(v));
    });
    g.stroke();
  });
  g.strokeStyle = "#999";
  g.beginPath();
  const now = X(position + view.info.first_step);
  g.moveTo(now, 0); g.lineTo(now, canvas.height); g.stroke();
  g.fillStyle = "#555";
  g.fillText(STREAMS.map((k) => k.replace("c2t/", "")).join(" · "), 4, 10);
  return canvas;
}

function hideTooltip() { document.getElementById("tooltip").hidden = true; }

let drawQueued = false;
function redraw() {
  if (drawQueued || failed) return;
  drawQueued = true;
  requestAnimationFrame(() => {
    drawQueued = false;
    drawNow();
  });
}

// Draw the current step in every view now (not at the next animation frame).
function drawNow() {
  if (failed) return;
  const step = Math.floor(position);
  let all = true;
  for (const v of views) all = v.draw(step) && all;
  const dt = (replays[0].run && replays[0].run.dt) || 1;
  document.getElementById("clock").textContent = `t = ${(step * dt).toFixed(0)} s`;
  document.getElementById("timeline").value = String(step);
  if (all) setStatus(`ready step ${step}`, "ready");
  else setStatus(`loading step ${step}`, "loading");
}

function maxSteps() { return Math.max(...replays.map((r) => r.n_steps)); }

function tick(now) {
  if (!playing || failed) { lastFrame = null; return; }
  if (lastFrame !== null) {
    const speed = Number(document.getElementById("speed").value);
    const dt = (replays[0].run && replays[0].run.dt) || 1;
    const ready = views.every((v) => v.chunks.has(v.chunkIndex(Math.min(Math.floor(position), v.info.n_steps - 1))));
    if (ready) position = Math.min(position + speed * (now - lastFrame) / 1000 / dt, maxSteps() - 1);
    if (position >= maxSteps() - 1) setPlaying(false);
  }
  lastFrame = now;
  redraw();
  requestAnimationFrame(tick);
}

function setPlaying(on) {
  playing = on;
  document.getElementById("play").innerHTML = on ? "&#10074;&#10074;" : "&#9654;";
  if (on) { lastFrame = null; requestAnimationFrame(tick); }
}

function installControls() {
  const timeline = document.getElementById("timeline");
  timeline.max = String(maxSteps() - 1);
  timeline.addEventListener("input", () => { position = Number(timeline.value); redraw(); });
  document.getElementById("play").addEventListener("click", () => setPlaying(!playing));
  document.addEventListener("keydown", (e) => {
    if (e.code === "Space") { e.preventDefault(); setPlaying(!playing); }
    if (e.code === "ArrowRight") { position = Math.min(position + 1, maxSteps() - 1); redraw(); }
    if (e.code === "ArrowLeft") { position = Math.max(position - 1, 0); redraw(); }
  });
  let drag = null;
  for (const v of views) {
    v.canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      const r = v.canvas.getBoundingClientRect();
      const mx = e.clientX - r.left - r.width / 2, my = e.clientY - r.top - r.height / 2;
      const f = Math.exp(-e.deltaY * 0.0015);
      shared.panX = mx - (mx - shared.panX) * f;
      shared.panY = my - (my - shared.panY) * f;
      shared.zoom *= f;
      redraw();
    }, { passive: false });
    v.canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
  }
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    shared.panX += e.clientX - drag[0];
    shared.panY += e.clientY - drag[1];
    drag = [e.clientX, e.clientY];
    redraw();
  });
  window.addEventListener("resize", () => { for (const v of views) v.resize(); redraw(); });
}

async function main() {
  setStatus("loading", "loading");
  replays = await getJSON("/api/replays");
  if (!replays.length) throw new Error("the server has no replay");
  const parent = document.getElementById("views");
  const data = await Promise.all(replays.map((_, k) =>
    Promise.all([getJSON(`/api/${k}/network`), getJSON(`/api/${k}/records`)])));
  data.forEach(([network, records], k) => views.push(new View(k, replays[k], network, records, parent)));
  for (const v of views) v.resize();
  installControls();
  const params = new URLSearchParams(window.location.search);
  if (params.has("step")) {
    const step = Number(params.get("step"));
    if (!Number.isInteger(step) || step < 0) throw new Error(`?step= must be a whole step >= 0, got ${params.get("step")}`);
    position = Math.min(step, maxSteps() - 1);
  }
  // fetch the first step's chunks before drawing: one unbroken chain of requests from the
  // page's load to its first frame (a headless browser's virtual time waits for requests)
  await Promise.all(views.map((v) =>
    v.load(v.chunkIndex(Math.min(Math.floor(position), v.info.n_steps - 1)))));
  if (params.has("hover")) { // ?hover=<signal>: show that signal's tooltip (for screenshots)
    const s = Number(params.get("hover"));
    const v = views[0];
    v.hover = s;
    const sig = v.net.signals[s];
    if (sig) {
      const r = v.canvas.getBoundingClientRect();
      const x = r.left + v.sx(sig.point[0]) / v.dpr, y = r.top + v.sy(sig.point[1]) / v.dpr;
      showTooltip(v, s, x, y);
    }
  }
  // drawn in the task that got the data: a headless browser's virtual time may run out
  // between the last request and the next animation frame
  drawNow();
  if (params.get("play") === "1") setPlaying(true);
}

main().catch((e) => fail(String((e && (e.stack || e.message)) || e)));
