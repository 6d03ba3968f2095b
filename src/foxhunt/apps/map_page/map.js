// The foxhunt map: draws /records.json (metres east/north of the origin) on the SVG #map and,
// for a live flight, polls /status.json and redraws when the records change (no reload).
// Screen position of a world point (x, y): (W/2 + (x - cx) s, H/2 - (y - cy) s), s in px per
// metre; #map carries cx, cy, s as data- attributes so that a test can map drawn points back.
"use strict";

const CHI2_95_2DOF = 5.991; // the 95 % ellipse: d^T P^-1 d = 5.991 (chi-square, 2 degrees of freedom)
const POLL_MS = 500;
const COLORS = ["#1f5fbf", "#c0392b", "#27ae60", "#8e44ad", "#d35400", "#16a085", "#2c3e50", "#7f8c8d"];
const SVGNS = "http://www.w3.org/2000/svg";

const state = {
  rec: null, // the records
  step: 0, // the index into rec.steps shown
  view: null, // {cx, cy, s}
  moved: false, // the operator panned or zoomed: keep the view on updates
  version: -1,
  config: new URLSearchParams(location.search).get("config"),
  playing: null,
  lost: false, // a live page whose server is gone
};

const $ = (id) => document.getElementById(id);

function el(name, attrs, parent) {
  const e = document.createElementNS(SVGNS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function clear(id) {
  const g = $(id);
  while (g.firstChild) g.removeChild(g.firstChild);
  return g;
}

function size() {
  const r = $("map").getBoundingClientRect();
  return { w: r.width || 800, h: r.height || 600 };
}

function px(x, y) {
  const { w, h } = size();
  const v = state.view;
  return [w / 2 + (x - v.cx) * v.s, h / 2 - (y - v.cy) * v.s];
}

function world(sx, sy) {
  const { w, h } = size();
  const v = state.view;
  return [v.cx + (sx - w / 2) / v.s, v.cy - (sy - h / 2) / v.s];
}

const fmt = (v) => v.toFixed(1);

// -- what is known at the step shown ---------------------------------------------------------
function stepsUpTo(i) {
  return state.rec.steps.slice(0, i + 1);
}

function lastWith(i, key) {
  for (let j = i; j >= 0; j--) if (state.rec.steps[j][key]) return state.rec.steps[j];
  return null;
}

function estimateAt(i) {
  const s = lastWith(i, "est");
  if (s) return { est: s.est, cov: s.cov, latlon: s.est_latlon, k: s.k };
  const f = state.rec.final;
  return f ? { est: f.est, cov: f.cov, latlon: f.est_latlon, k: null } : null;
}

// -- the view --------------------------------------------------------------------------------
function extent() {
  const r = state.rec;
  const xs = [], ys = [];
  const add = (p, pad) => { if (p) { xs.push(p[0] - (pad || 0), p[0] + (pad || 0)); ys.push(p[1] - (pad || 0), p[1] + (pad || 0)); } };
  for (const s of r.steps) {
    (s.uavs || []).forEach((u) => add(u));
    add(s.est);
    add(s.truth);
    (s.targets || []).forEach((t) => add(t));
  }
  if (r.final) add(r.final.est, 3 * Math.sqrt(Math.max(r.final.cov[0][0], r.final.cov[1][1])));
  const last = r.steps.length ? estimateAt(r.steps.length - 1) : null;
  if (last && r.standoff) add(last.est, r.standoff); // the standoff circle about the latest estimate
  (r.no_fly || []).forEach((z) => add(z.center, z.radius));
  if (r.area) { add(r.area[0]); add(r.area[1]); }
  if (!xs.length) return { x0: -1000, x1: 1000, y0: -1000, y1: 1000 };
  return { x0: Math.min(...xs), x1: Math.max(...xs), y0: Math.min(...ys), y1: Math.max(...ys) };
}

function fit() {
  const e = extent();
  const { w, h } = size();
  const dx = Math.max(e.x1 - e.x0, 200), dy = Math.max(e.y1 - e.y0, 200);
  state.view = { cx: (e.x0 + e.x1) / 2, cy: (e.y0 + e.y1) / 2, s: 0.88 * Math.min(w / dx, h / dy) };
}

function nice(v) {
  // the 1-2-5 number at least v
  const p = Math.pow(10, Math.floor(Math.log10(v)));
  for (const m of [1, 2, 5, 10]) if (m * p >= v) return m * p;
  return 10 * p;
}

function latlonText(ll) {
  // WGS-84 degrees to 1e-7 (about 1 cm), as fly and locate print them
  return `${Math.abs(ll[0]).toFixed(7)} ${ll[0] < 0 ? "S" : "N"}, ${Math.abs(ll[1]).toFixed(7)} ${ll[1] < 0 ? "W" : "E"}`;
}

function distText(m) {
  return m >= 1000 ? `${+(m / 1000).toFixed(3)} km` : `${+m.toFixed(3)} m`;
}

// -- drawing ---------------------------------------------------------------------------------
function drawGrid() {
  const g = clear("grid");
  const { w, h } = size();
  const sp = nice(90 / state.view.s);
  const [x0, y1] = world(0, 0), [x1, y0] = world(w, h);
  let n = 0;
  for (let x = Math.ceil(x0 / sp) * sp; x <= x1; x += sp) {
    const [sx] = px(x, 0);
    el("line", { class: "grid-line", x1: sx, y1: 0, x2: sx, y2: h }, g);
    el("text", { class: "grid-label", x: sx + 2, y: h - 4 }, g).textContent = x === 0 ? "0" : `${distText(Math.abs(x))} ${x < 0 ? "W" : "E"}`;
    n++;
  }
  for (let y = Math.ceil(y0 / sp) * sp; y <= y1; y += sp) {
    const [, sy] = px(0, y);
    el("line", { class: "grid-line", x1: 0, y1: sy, x2: w, y2: sy }, g);
    el("text", { class: "grid-label", x: 3, y: sy - 3 }, g).textContent = y === 0 ? "0" : `${distText(Math.abs(y))} ${y < 0 ? "S" : "N"}`;
    n++;
  }
  g.setAttribute("data-count", n);
  g.setAttribute("data-spacing", sp);
}

function drawScaleAndNorth() {
  const { w, h } = size();
  const len = nice(120 / state.view.s);
  const g = clear("scalebar");
  const l = len * state.view.s;
  // above the grid's labels along the bottom edge, on a white card
  el("rect", { class: "scale-card", x: 12, y: h - 66, width: l + 18, height: 34, rx: 3 }, g);
  el("path", { class: "scalebar", d: `M 20 ${h - 44} v 6 h ${l} v -6` }, g);
  el("text", { class: "scale-label", x: 20, y: h - 50 }, g).textContent = distText(len);
  g.setAttribute("data-metres", len);
  g.setAttribute("data-pixels", l);
  const n = clear("north");
  el("path", { class: "north-arrow", d: `M ${w - 30} 18 l 9 26 l -9 -7 l -9 7 z` }, n);
  el("text", { class: "north-label", x: w - 34, y: 58 }, n).textContent = "N";
}

function drawTiles() {
  const g = clear("tiles");
  const r = state.rec;
  if (!r.tiles || !r.origin) return;
  // Web Mercator tiles placed by their corners, converted to the local frame near the origin
  // (east = R cos(lat0) dlon, north = R dlat: a fraction of a per cent off across tens of km).
  const R = 6378137, lat0 = r.origin.latitude, lon0 = r.origin.longitude, rad = Math.PI / 180;
  const toLocal = (lat, lon) => [R * Math.cos(lat0 * rad) * (lon - lon0) * rad, R * (lat - lat0) * rad];
  const toLatLon = (x, y) => [lat0 + y / R / rad, lon0 + x / (R * Math.cos(lat0 * rad)) / rad];
  const z = Math.max(0, Math.min(19, Math.round(Math.log2(156543.03 * Math.cos(lat0 * rad) * state.view.s))));
  const n = Math.pow(2, z);
  const tx = (lon) => Math.floor(((lon + 180) / 360) * n);
  const ty = (lat) => Math.floor(((1 - Math.log(Math.tan(lat * rad) + 1 / Math.cos(lat * rad)) / Math.PI) / 2) * n);
  const lonOf = (x) => (x / n) * 360 - 180;
  const latOf = (y) => Math.atan(Math.sinh(Math.PI * (1 - (2 * y) / n))) / rad;
  const { w, h } = size();
  const [wx0, wy1] = world(0, 0), [wx1, wy0] = world(w, h);
  const [latN, lonW] = toLatLon(wx0, wy1), [latS, lonE] = toLatLon(wx1, wy0);
  let count = 0;
  for (let x = tx(lonW); x <= tx(lonE) && count < 100; x++) {
    for (let y = ty(latN); y <= ty(latS) && count < 100; y++) {
      const [ax, ay] = px(...toLocal(latOf(y), lonOf(x)));
      const [bx, by] = px(...toLocal(latOf(y + 1), lonOf(x + 1)));
      const url = r.tiles.replace("{z}", z).replace("{x}", x).replace("{y}", y);
      el("image", { class: "tile", href: url, x: ax, y: ay, width: bx - ax, height: by - ay, preserveAspectRatio: "none" }, g);
      count++;
    }
  }
  g.setAttribute("data-count", count);
}

function drawConstraints() {
  const r = state.rec;
  const a = clear("area");
  if (r.area) {
    const [p, q] = [px(r.area[0][0], r.area[1][1]), px(r.area[1][0], r.area[0][1])];
    el("rect", { class: "area", x: p[0], y: p[1], width: q[0] - p[0], height: q[1] - p[1] }, a);
  }
  const g = clear("nofly");
  for (const z of r.no_fly || []) {
    const [sx, sy] = px(z.center[0], z.center[1]);
    el("circle", { class: "nofly", cx: sx, cy: sy, r: z.radius * state.view.s, "data-x": z.center[0], "data-y": z.center[1], "data-r": z.radius }, g);
  }
  g.setAttribute("data-count", (r.no_fly || []).length);
}

function drawTracks() {
  const r = state.rec;
  const g = clear("tracks");
  for (let i = 0; i < r.n_uav; i++) {
    const color = COLORS[i % COLORS.length];
    const pts = (from, to) => r.steps.slice(from, to).map((s) => s.uavs && s.uavs[i]).filter(Boolean).map((p) => px(p[0], p[1]).map(fmt).join(","));
    const past = pts(0, state.step + 1), future = pts(state.step, r.steps.length);
    el("polyline", { class: "track-future", stroke: color, points: future.join(" ") }, g);
    el("polyline", { class: "track", stroke: color, points: past.join(" "), "data-uav": i + 1, "data-count": past.length }, g);
  }
  const e = clear("estimate-track");
  const ests = stepsUpTo(state.step).map((s) => s.est).filter(Boolean);
  el("polyline", { class: "est-track", points: ests.map((p) => px(p[0], p[1]).map(fmt).join(",")).join(" "), "data-count": ests.length }, e);
}

function ellipsePoints(est, cov) {
  // est + sqrt(5.991) * (the eigenvector axes scaled by sqrt(eigenvalue)) around a circle
  const [a, b, c] = [cov[0][0], cov[0][1], cov[1][1]];
  const m = (a + c) / 2, d = Math.sqrt(((a - c) / 2) ** 2 + b * b);
  const l1 = Math.max(m + d, 0), l2 = Math.max(m - d, 0);
  const th = 0.5 * Math.atan2(2 * b, a - c);
  const k = Math.sqrt(CHI2_95_2DOF);
  const out = [];
  for (let j = 0; j < 96; j++) {
    const u = (2 * Math.PI * j) / 96;
    const ex = k * Math.sqrt(l1) * Math.cos(u), ey = k * Math.sqrt(l2) * Math.sin(u);
    out.push([est[0] + ex * Math.cos(th) - ey * Math.sin(th), est[1] + ex * Math.sin(th) + ey * Math.cos(th)]);
  }
  return { points: out, major: k * Math.sqrt(l1), minor: k * Math.sqrt(l2), angle: (th * 180) / Math.PI };
}

function drawEstimate() {
  const e = estimateAt(state.step);
  const g = clear("ellipse");
  const m = clear("markers");
  const info = $("estimate-info");
  info.textContent = "";
  const truth = (lastWith(state.step, "truth") || {}).truth;
  if (truth) {
    const [sx, sy] = px(truth[0], truth[1]);
    el("path", { id: "truth", class: "truth", d: `M ${fmt(sx)} ${fmt(sy - 7)} l 2 5 h 5 l -4 3 l 2 6 l -5 -4 l -5 4 l 2 -6 l -4 -3 h 5 z`, "data-x": truth[0], "data-y": truth[1] }, m);
  }
  if (!e) return;
  if (e.cov) {
    const ell = ellipsePoints(e.est, e.cov);
    el("polygon", {
      id: "ellipse95", class: "ellipse", points: ell.points.map((p) => px(p[0], p[1]).map(fmt).join(",")).join(" "),
      "data-count": ell.points.length, "data-semi-major": ell.major, "data-semi-minor": ell.minor,
    }, g);
    info.textContent = `estimate x ${e.est[0].toFixed(1)} m, y ${e.est[1].toFixed(1)} m; 95 % ellipse ${distText(ell.major)} × ${distText(ell.minor)}`;
  }
  if (e.latlon) info.textContent += `; ${latlonText(e.latlon)}`;
  const [sx, sy] = px(e.est[0], e.est[1]);
  if (state.rec.standoff) {
    // the standoff the planner keeps from the estimate
    el("circle", { id: "standoff", class: "standoff", cx: sx, cy: sy, r: state.rec.standoff * state.view.s, "data-r": state.rec.standoff }, m);
  }
  el("circle", { id: "estimate", class: "estimate", cx: sx, cy: sy, r: 5, "data-x": e.est[0], "data-y": e.est[1] }, m);
}

function contour(f, w, h, cell) {
  // marching squares of f(screen x, y) = 0 over the visible window: segments [x1, y1, x2, y2]
  const nx = Math.ceil(w / cell) + 1, ny = Math.ceil(h / cell) + 1;
  const v = new Float64Array(nx * ny);
  for (let j = 0; j < ny; j++) for (let i = 0; i < nx; i++) v[j * nx + i] = f(i * cell, j * cell);
  const segs = [];
  const cross = (x1, y1, a, x2, y2, b) => { const t = a / (a - b); return [x1 + t * (x2 - x1), y1 + t * (y2 - y1)]; };
  for (let j = 0; j < ny - 1; j++) {
    for (let i = 0; i < nx - 1; i++) {
      const x = i * cell, y = j * cell;
      const a = v[j * nx + i], b = v[j * nx + i + 1], c = v[(j + 1) * nx + i + 1], d = v[(j + 1) * nx + i];
      const pts = [];
      if ((a > 0) !== (b > 0)) pts.push(cross(x, y, a, x + cell, y, b));
      if ((b > 0) !== (c > 0)) pts.push(cross(x + cell, y, b, x + cell, y + cell, c));
      if ((c > 0) !== (d > 0)) pts.push(cross(x + cell, y + cell, c, x, y + cell, d));
      if ((d > 0) !== (a > 0)) pts.push(cross(x, y + cell, d, x, y, a));
      for (let p = 0; p + 1 < pts.length; p += 2) segs.push([...pts[p], ...pts[p + 1]]);
    }
  }
  return segs;
}

function drawHyperbolas() {
  const g = clear("hyperbolas");
  const s = lastWith(state.step, "tdoa");
  g.setAttribute("data-k", s ? s.k : "");
  if (!s) return;
  const { w, h } = size();
  const he = state.rec.emitter_altitude || 0;
  const ref = s.tdoa.ref;
  for (const o of s.tdoa.others) {
    // the emitter's ground points p where |p - ref| - |p - uav| = z (3-D ranges, the UAV heights)
    const f = (sx, sy) => {
      const [x, y] = world(sx, sy);
      const r1 = Math.hypot(x - ref[0], y - ref[1], he - ref[2]);
      const rj = Math.hypot(x - o.pos[0], y - o.pos[1], he - o.pos[2]);
      return r1 - rj - o.z;
    };
    const segs = contour(f, w, h, 4);
    const d = segs.map((q) => `M${fmt(q[0])} ${fmt(q[1])}L${fmt(q[2])} ${fmt(q[3])}`).join("");
    el("path", { class: "hyperbola", d, "data-ref": s.tdoa.ref_uav, "data-uav": o.uav, "data-z": o.z, "data-segments": segs.length }, g);
  }
  g.setAttribute("data-count", s.tdoa.others.length);
}

function drawUavsAndTargets() {
  const r = state.rec;
  const g = clear("uavs");
  const t = clear("targets");
  const now = r.steps[state.step];
  let nt = 0;
  for (let i = 0; i < r.n_uav; i++) {
    const color = COLORS[i % COLORS.length];
    let p = null;
    for (let j = state.step; j >= 0 && !p; j--) p = r.steps[j].uavs && r.steps[j].uavs[i];
    let target = null;
    for (let j = state.step; j >= 0 && !target; j--) target = r.steps[j].targets && r.steps[j].targets[i];
    if (target) {
      const [tx, ty] = px(target[0], target[1]);
      if (p) { const [ux, uy] = px(p[0], p[1]); el("line", { class: "target-line", x1: ux, y1: uy, x2: tx, y2: ty }, t); }
      el("rect", { class: "target", x: tx - 5, y: ty - 5, width: 10, height: 10, "data-uav": i + 1, "data-x": target[0], "data-y": target[1] }, t);
      nt++;
    }
    if (!p) continue;
    const [sx, sy] = px(p[0], p[1]);
    el("circle", { class: "uav", cx: sx, cy: sy, r: 6, fill: color, "data-uav": i + 1, "data-x": p[0], "data-y": p[1] }, g);
    el("text", { class: "uav-label", x: sx + 8, y: sy - 8, fill: color }, g).textContent = `UAV ${i + 1}`;
  }
  t.setAttribute("data-count", nt);
  void now;
}

function drawEvents() {
  const ul = $("events");
  while (ul.firstChild) ul.removeChild(ul.firstChild);
  const shown = [];
  for (const s of stepsUpTo(state.step).reverse()) {
    const words = [...(s.flags || []), ...(s.events || [])];
    if (!words.length) continue;
    shown.push(s);
    const li = document.createElement("li");
    li.className = "event";
    li.dataset.k = s.k;
    li.textContent = `k ${s.k}${s.t != null ? ` t ${s.t.toFixed(1)} s` : ""}: ${words.join(" ")}`;
    ul.appendChild(li);
    if (shown.length >= 200) break;
  }
  if (!shown.length) { const li = document.createElement("li"); li.textContent = "none so far"; ul.appendChild(li); }
}

function render() {
  const r = state.rec;
  if (!r) return;
  const m = $("map");
  if (!state.view) fit();
  m.dataset.cx = state.view.cx;
  m.dataset.cy = state.view.cy;
  m.dataset.scale = state.view.s;
  const { w, h } = size();
  m.dataset.width = w;
  m.dataset.height = h;
  drawTiles();
  if (!(r.tiles && r.origin)) drawGrid(); else clear("grid"); // tiles need an origin to be placed
  drawConstraints();
  if (!r.steps.length) return;
  drawTracks();
  drawHyperbolas();
  drawEstimate();
  drawUavsAndTargets();
  drawScaleAndNorth();
  drawEvents();
  const s = r.steps[state.step];
  $("stepinfo").textContent = `step ${s.k} of ${r.steps[r.steps.length - 1].k}` + (s.t != null ? (r.kind === "locate" ? `, emission at ${s.t} s` : `, t ${s.t.toFixed(1)} s`) : "");
  document.body.dataset.step = s.k;
}

function banner() {
  const b = $("banner");
  const r = state.rec;
  b.className = "banner";
  if (state.lost || (r && r.ended)) {
    b.classList.add("ended");
    b.textContent = "flight ended" + (r && r.message ? `: ${r.message}` : " (fly has stopped serving this page)");
    document.body.dataset.ended = "1";
  } else if (r && r.live) {
    b.classList.add(r.waiting ? "waiting" : "live");
    b.textContent = r.waiting ? "live: waiting for the flight's first step" : "live";
  } else {
    b.textContent = r ? `${r.kind} records` : "";
  }
}

// -- data ------------------------------------------------------------------------------------
async function load() {
  const q = state.config ? `?config=${encodeURIComponent(state.config)}` : "";
  const res = await fetch(`records.json${q}`, { cache: "no-store" });
  const rec = await res.json();
  if (rec.error) {
    $("title").textContent = rec.error;
    return;
  }
  const first = !state.rec;
  const atEnd = !state.rec || state.step >= state.rec.steps.length - 1;
  state.rec = rec;
  state.version = rec.version;
  $("title").textContent = rec.title;
  document.title = `foxhunt map: ${rec.title}`;
  const slider = $("slider");
  slider.max = Math.max(rec.steps.length - 1, 0);
  if (first) {
    const want = new URLSearchParams(location.search).get("step");
    const i = want === null ? -1 : rec.steps.findIndex((s) => String(s.k) === want);
    state.step = i >= 0 ? i : +slider.max; // the latest, unless ?step=K asks for another
    setupConfigs(rec);
  } else if ($("follow").checked && (atEnd || rec.live)) {
    state.step = +slider.max;
  }
  state.step = Math.min(state.step, +slider.max);
  slider.value = state.step;
  if (!state.moved) state.view = null;
  document.body.dataset.steps = rec.steps.length;
  document.body.dataset.version = rec.version;
  document.body.dataset.kind = rec.kind;
  banner(); // before drawing: the header's content must not move the map after it is drawn
  render();
  document.body.dataset.ready = "1";
}

function setupConfigs(rec) {
  if (!rec.configs || $("config").options.length) return; // the menu is made once
  $("config-box").hidden = false;
  const sel = $("config");
  for (const c of rec.configs) {
    const o = document.createElement("option");
    o.value = o.textContent = c;
    if (c === rec.config) o.selected = true;
    sel.appendChild(o);
  }
  sel.addEventListener("change", () => {
    state.config = sel.value;
    state.rec = null;
    state.moved = false;
    load();
  });
}

async function poll() {
  if (!state.rec || !state.rec.live || state.rec.ended) return;
  try {
    const res = await fetch("status.json", { cache: "no-store" });
    const st = await res.json();
    if (st.ended) {
      // said at once: the server may be gone before the records are fetched again
      state.rec.ended = true;
      state.rec.message = st.message;
      banner();
    }
    if (st.version !== state.version) await load().catch((e) => { if (!st.ended) throw e; });
    if (st.ended) return;
  } catch (e) {
    state.lost = true; // fly has exited and its server with it
    banner();
    return;
  }
  setTimeout(poll, POLL_MS);
}

// -- controls --------------------------------------------------------------------------------
function setStep(i) {
  state.step = Math.max(0, Math.min(i, state.rec.steps.length - 1));
  $("slider").value = state.step;
  if (state.step < state.rec.steps.length - 1) $("follow").checked = false;
  render();
}

$("slider").addEventListener("input", (ev) => setStep(+ev.target.value));
$("fit").addEventListener("click", () => { state.moved = false; fit(); render(); });
$("play").addEventListener("click", () => {
  if (state.playing) { clearInterval(state.playing); state.playing = null; $("play").innerHTML = "&#9654;"; return; }
  if (state.step >= state.rec.steps.length - 1) setStep(0);
  $("play").innerHTML = "&#10074;&#10074;";
  state.playing = setInterval(() => {
    if (state.step >= state.rec.steps.length - 1) { $("play").click(); return; }
    setStep(state.step + 1);
  }, 60);
});
document.addEventListener("keydown", (ev) => {
  if (!state.rec || ev.target === $("slider") || ev.target === $("config")) return; // they take their own keys
  if (ev.key === "ArrowRight") setStep(state.step + 1);
  else if (ev.key === "ArrowLeft") setStep(state.step - 1);
  else if (ev.key === " ") { ev.preventDefault(); $("play").click(); }
});
const map = $("map");
map.addEventListener("wheel", (ev) => {
  if (!state.view) return;
  ev.preventDefault();
  const r = map.getBoundingClientRect();
  const [x, y] = world(ev.clientX - r.left, ev.clientY - r.top);
  const k = Math.exp(-ev.deltaY * 0.0015);
  state.view.s *= k;
  state.view.cx = x + (state.view.cx - x) / k; // the point under the cursor stays put
  state.view.cy = y + (state.view.cy - y) / k;
  state.moved = true;
  render();
}, { passive: false });
let drag = null;
map.addEventListener("mousedown", (ev) => { drag = [ev.clientX, ev.clientY]; map.style.cursor = "grabbing"; });
window.addEventListener("mouseup", () => { drag = null; map.style.cursor = ""; });
map.addEventListener("mousemove", (ev) => {
  // where the pointer is, and how far from the estimate: what an operator reads off a map
  if (!state.view || !state.rec || !state.rec.steps.length) return;
  const r = map.getBoundingClientRect();
  const [x, y] = world(ev.clientX - r.left, ev.clientY - r.top);
  const e = estimateAt(state.step);
  const d = e ? `, ${distText(Math.hypot(x - e.est[0], y - e.est[1]))} from the estimate` : "";
  $("pointer").textContent = `pointer x ${x.toFixed(0)} m, y ${y.toFixed(0)} m${d}`;
});
window.addEventListener("mousemove", (ev) => {
  if (!drag || !state.view) return;
  state.view.cx -= (ev.clientX - drag[0]) / state.view.s;
  state.view.cy += (ev.clientY - drag[1]) / state.view.s;
  drag = [ev.clientX, ev.clientY];
  state.moved = true;
  render();
});
window.addEventListener("resize", () => render());

load().then(() => setTimeout(poll, POLL_MS)).catch((e) => { $("title").textContent = `cannot load the records: ${e}`; });
