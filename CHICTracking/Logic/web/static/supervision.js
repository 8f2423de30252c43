// CHIC Tracking supervision page. Read-only: it listens to /events (server-sent events), fetches
// each new frame's pixels from /slice/<frame>, and draws. Overlay coordinates are pixel indices of
// the slice (i along a row, j down the columns; pixel (0,0)'s centre is (0,0)), drawn at +0.5 so
// that a marker sits on its pixel's centre. Time plots and the refusal list keep what the server
// sends (it sends each record once per page).
"use strict";

const THESIS = ["depth_mm", "centre_x_mm", "centre_y_mm", "elevation_deg", "direction_deg", "twist_deg"];
const PLOTS = ["depth_mm", "elevation_deg", "direction_deg", "twist_deg"];
const PLOT_SPAN_S = 120;          // the time plots show the last two minutes of acquisition time
const JOIN_PX = 3;                // a line joins points at least this far apart on the time axis; closer
                                  // ones (a burst: a volume's slices, a folder sent at once) stay points
const KEEP_POINTS = 2000;
const TUBE_COLOURS = { R: "#ff5a5a", B: "#5a9bff", G: "#52d273" };
const SVG_NS = "http://www.w3.org/2000/svg";

const page = {
  latest: null,        // the newest frame view
  frames: new Map(),   // frame -> view, the last few (so pixels are drawn with their own overlay)
  shown: 0,            // frame whose pixels are on screen
  fetching: false,
  pixels: null,        // Float32Array of the frame shown
  history: [],
  refusals: [],
  view: { scale: 1, x: 0, y: 0 },
  base: 1,
  latencies: [],       // push latency per frame pushed live (ms): observe() on the server to here
  messages: 0,
  plotted: {},         // canvas id -> series -> {points: [[x, y], ...], lines}: what the plots drew
  accuracyShown: "",   // the accuracy records the table shows (JSON)
};
window.chicSupervision = page;   // for tests and the console

const $ = (id) => document.getElementById(id);
const fmt = (v, digits) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));
const UNDEFINED = "—";   // a value that exists but means nothing here (the direction at zero elevation)

function setText(id, text) {
  const el = $(id);
  if (el && el.textContent !== text) el.textContent = text;
}

// ---- the event stream --------------------------------------------------------------------
function connect() {
  const source = new EventSource("events");
  source.onopen = () => setText("connection", "live");
  source.onerror = () => setText("connection", "connection lost: retrying…");
  source.onmessage = (event) => receive(JSON.parse(event.data));
}

function receive(message) {
  const arrived = Date.now();
  if (message.frame) {
    const view = message.frame;
    // the first message brings the state as it was when the page opened: not a push
    if (page.messages > 0) page.latencies.push(arrived - view.observed_time * 1000);
    if (page.latencies.length > 1000) page.latencies.shift();
    page.latest = view;
    page.frames.set(view.frame, view);
    for (const key of page.frames.keys()) if (key < view.frame - 8) page.frames.delete(key);
    showNumbers(view);
    requestPixels();
  }
  for (const point of message.history) page.history.push(point);
  if (page.history.length > KEEP_POINTS) page.history.splice(0, page.history.length - KEEP_POINTS);
  for (const r of message.refusals) page.refusals.unshift(r);
  if (page.refusals.length > 200) page.refusals.length = 200;
  if (message.refusals.length) showRefusals(message.refusals);
  showCounters(message.counters);
  showLink(message.link);
  showAccuracy(message.accuracy || []);
  if (message.history.length) drawPlots();
  page.messages += 1;
  const median = sortedMedian(page.latencies);
  setText("latency", median === null ? "–" : `${median.toFixed(0)} ms (median)`);
}

function sortedMedian(values) {
  if (!values.length) return null;
  const s = [...values].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

// ---- numbers -----------------------------------------------------------------------------
function showNumbers(view) {
  const badge = $("verdict");
  badge.className = "badge " + (view.status.code === 1 ? "ok" : view.published ? "held" : "refused");
  setText("status-name", view.status.name);
  setText("status-code", `(${view.status.code})`);
  setText("status-text", view.status.text);
  const thesis = view.thesis, errors = view.standard_errors;
  for (const key of THESIS) {
    setText(`thesis-${key}`, thesis ? fmt(thesis[key], key.endsWith("deg") ? 2 : 3) : "–");
    setText(`se-${key}`, errors ? fmt(errors[key], 3) : "–");
  }
  // within 2σ of zero elevation the axis barely tilts: its direction is noise, not a reading
  const undefinedDirection = Boolean(thesis) && view.direction_defined === false;
  if (undefinedDirection) { setText("thesis-direction_deg", UNDEFINED); setText("se-direction_deg", UNDEFINED); }
  $("thesis-direction_deg").title = undefinedDirection ? "undefined: the elevation is within 2σ of 0" : "";
  setText("se-axis_deg", errors ? fmt(errors.axis_deg, 3) : "–");
  showFused(view.fused);
  setText("target-error", fmt(view.target_error_mm, 3));
  setText("rms", fmt(view.rms_mm, 3));
  setText("spots", view.registered || view.spots_found ? String(view.spots_found) : "–");
  setText("hint", view.hint ? `symmetry: ${view.hint}` : "");
  const c = view.correction;
  setText("correction-mm", c ? fmt(c.distance_mm, 2) : "–");
  setText("correction-deg", c ? fmt(c.angle_deg, 2) : "–");
  setText("correction-detail", c ? `translation (${c.translation_mm.map((v) => fmt(v, 2)).join(", ")}) mm · rotation (${c.rotation_vector_deg.map((v) => fmt(v, 2)).join(", ")})°`
    : view.published ? "no TargetToScanner" : "");
  const body = $("gates").tBodies[0];
  body.replaceChildren(...view.verdicts.map((v) => {
    const row = document.createElement("tr");
    row.dataset.gate = v.name;
    row.innerHTML = `<td class="${v.ok ? "ok" : "no"}">${v.ok ? "✔" : "✘"}</td><td></td><td class="muted"></td>`;
    row.cells[1].textContent = v.label;
    row.cells[2].textContent = v.reason;
    return row;
  }));
  showScanPlane(view.scan_plane);
  const time = new Date(view.acquired_time * 1000).toLocaleTimeString();
  setText("frame-info", `frame ${view.frame} · ${time} · ${fmt(view.processing_ms, 1)} ms` + (view.image.crop ? " · tracking area" : ""));
}

// the still frame's slices fused (what the correction is computed from), beside the slice's own pose
function showFused(fused) {
  const thesis = fused && fused.thesis, errors = fused && fused.standard_errors;
  for (const key of THESIS) {
    setText(`fused-${key}`, thesis ? fmt(thesis[key], key.endsWith("deg") ? 2 : 3) : "–");
    setText(`fused-se-${key}`, errors ? fmt(errors[key], 3) : "–");
  }
  if (thesis && fused.direction_defined === false) { setText("fused-direction_deg", UNDEFINED); setText("fused-se-direction_deg", UNDEFINED); }
  setText("fused-se-axis_deg", errors ? fmt(errors.axis_deg, 3) : "–");
  setText("fused-info", !fused ? "not fused (the frame moves, or no accepted pose)"
    : `FiducialToScannerFused: ${fused.slices} slice${fused.slices === 1 ? "" : "s"}` + (fused.reset ? ` (started again: ${fused.reset})` : ""));
}

// the scan plane after the newest frame (serve --scan-plane): FOLLOWED or HELD and why, and the last
// plane sent; while tracking is lost it is the plane held
function showScanPlane(sp) {
  setText("plane-mode", sp ? sp.mode || "" : "off");
  const state = $("plane-state");
  state.className = "plane-state" + (sp ? (sp.state === "HELD" ? " held" : " followed") : "");
  setText("plane-state", sp ? sp.state : "–");
  setText("plane-reason", sp ? sp.reason : "");
  const p = sp && sp.plane;
  setText("plane-centre", p ? `(${p.centre_mm.map((v) => fmt(v, 2)).join(", ")})` : "–");
  setText("plane-normal", p ? `(${p.normal.map((v) => fmt(v, 4)).join(", ")})` : "–");
  setText("plane-tilt", p ? fmt(p.tilt_deg, 2) : "–");
  setText("plane-frame", p ? `#${p.frame}` + (sp.moved ? "" : " (held)") : "–");
}

function showCounters(c) {
  for (const key of ["received", "tracked", "skipped", "refusals", "bad_images", "data_sets_refused"]) {
    setText(`counter-${key}`, String(c[key] ?? 0));
  }
  setText("counter-coalesced", String(c.page_frames_coalesced ?? 0));
}

function showLink(link) {
  if (!link) {
    for (const id of ["phase", "awaiting", "remaining"]) setText(id, "–");
    setText("link", "no robot link");
    setText("waiting", "");
    return;
  }
  setText("link", `${link.protocol}: ${link.name} (${link.code}) ${link.text}`);
  setText("phase", link.phase || "–");
  // read-only: the page shows what awaits the operator, it never approves
  setText("awaiting", link.awaiting || "–");
  setText("waiting", link.waiting || "");
  setText("remaining", link.remaining_mm == null ? "–" : `${link.remaining_mm.toFixed(1)} mm`);
}

// requested against reached: the server's last five moves, newest on top, redrawn only when they change
function showAccuracy(records) {
  const key = JSON.stringify(records);
  if (key === page.accuracyShown) return;
  page.accuracyShown = key;
  $("accuracy").tBodies[0].replaceChildren(...[...records].reverse().map((r) => {
    const row = document.createElement("tr");
    row.dataset.t = r.t;
    for (const text of [new Date(r.t * 1000).toLocaleTimeString(), `${r.protocol} ${r.move}`, fmt(r.tracked_mm, 3),
                        fmt(r.tracked_deg, 3), fmt(r.tracked_target_mm, 3), fmt(r.reported_mm, 3),
                        fmt(r.reported_deg, 3), fmt(r.predicted_mm, 3)]) {
      const td = document.createElement("td");
      td.textContent = text;
      row.append(td);
    }
    return row;
  }));
}

// the new ones on top, the list cut at 50 rows (not redrawn: at 30 images/s most messages bring one)
function showRefusals(added) {
  const body = $("refusals").tBodies[0];
  body.prepend(...added.slice(-50).reverse().map((r) => {
    const row = document.createElement("tr");
    row.dataset.frame = r.frame;
    row.innerHTML = "<td></td><td></td><td class='name'></td><td></td>";
    // a tracked frame by its number; an image never tracked, a data set refused on receipt by their kind
    row.cells[0].textContent = r.kind === "slice" ? `#${r.frame}` : r.kind;
    row.cells[1].textContent = new Date(r.t * 1000).toLocaleTimeString();
    row.cells[2].textContent = r.status;
    row.cells[3].textContent = r.text;
    return row;
  }));
  while (body.rows.length > 50) body.lastElementChild.remove();
}

// ---- the slice and its overlay ---------------------------------------------------------------
async function requestPixels() {
  if (page.fetching || !page.latest || page.latest.frame === page.shown) return;
  page.fetching = true;
  const frame = page.latest.frame;
  try {
    const response = await fetch(`slice/${frame}`, { cache: "no-store" });
    if (response.ok) {
      page.pixels = new Float32Array(await response.arrayBuffer());
      page.shown = frame;
      drawSlice(page.frames.get(frame) || page.latest);
    }
  } finally {
    page.fetching = false;
  }
  if (page.latest.frame !== page.shown) requestPixels();   // newer ones came meanwhile: the newest
}

function windowOf(view) {
  if ($("auto-window").checked || $("width").value === "") {
    const [lo, hi] = view.image.window;
    $("level").value = ((lo + hi) / 2).toFixed(1);
    $("width").value = (hi - lo).toFixed(1);
    return [lo, hi];
  }
  const level = Number($("level").value), width = Math.max(Number($("width").value), 1e-6);
  return [level - width / 2, level + width / 2];
}

function drawSlice(view) {
  const { rows, cols } = view.image;
  const canvas = $("slice");
  if (canvas.width !== cols || canvas.height !== rows) {
    canvas.width = cols; canvas.height = rows;
    fitStage(rows, cols);
  }
  const [lo, hi] = windowOf(view);
  const scale = 255 / (hi - lo);
  const ctx = canvas.getContext("2d");
  const img = ctx.createImageData(cols, rows);
  const px = page.pixels;
  for (let n = 0, p = 0; n < px.length; n++, p += 4) {
    const g = Math.max(0, Math.min(255, (px[n] - lo) * scale));
    img.data[p] = img.data[p + 1] = img.data[p + 2] = g;
    img.data[p + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  drawOverlay(view);
}

function tubeColour(name) { return TUBE_COLOURS[name[0]] || "#ffd24a"; }

function drawOverlay(view) {
  const svg = $("overlay");
  const { rows, cols, spacing_mm } = view.image;
  svg.setAttribute("viewBox", `0 0 ${cols} ${rows}`);
  const label = 13 / page.base;               // about 13 screen pixels at zoom 1
  const radius = view.image.tube_radius_mm / Math.min(...spacing_mm);   // the tubes' radius, in pixels
  const items = [];
  if (view.image.crop) {
    const [i0, i1, j0, j1] = view.image.crop;
    items.push(el("rect", { x: i0, y: j0, width: i1 - i0, height: j1 - j0, class: "crop", fill: "none",
      stroke: "#888", "stroke-dasharray": "4 3", "vector-effect": "non-scaling-stroke" }));
  }
  for (const p of view.predicted) {
    const x = p.i + 0.5, y = p.j + 0.5, d = radius * 0.8;
    const g = el("g", { class: "predicted", "data-tube": p.tube, "data-i": p.i, "data-j": p.j });
    g.append(el("line", { x1: x - d, y1: y - d, x2: x + d, y2: y + d, stroke: "#55e0ff", "vector-effect": "non-scaling-stroke", "stroke-width": 1.5 }),
             el("line", { x1: x - d, y1: y + d, x2: x + d, y2: y - d, stroke: "#55e0ff", "vector-effect": "non-scaling-stroke", "stroke-width": 1.5 }));
    items.push(g);
  }
  for (const s of view.spots) {
    const x = s.i + 0.5, y = s.j + 0.5;
    items.push(el("circle", { class: "spot", "data-tube": s.tube, cx: x, cy: y, r: radius * 1.6, fill: "none",
      stroke: tubeColour(s.tube), "stroke-width": 2, "vector-effect": "non-scaling-stroke" }));
    const text = el("text", { x: x + radius * 1.9, y: y - radius * 1.9, fill: tubeColour(s.tube), "font-size": label, class: "label" });
    text.textContent = s.tube;
    items.push(text);
  }
  svg.replaceChildren(...items);
}

function el(name, attributes) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attributes)) node.setAttribute(k, v);
  return node;
}

// ---- zoom and pan ------------------------------------------------------------------------------
function fitStage(rows, cols) {
  const viewport = $("viewport");
  page.base = Math.min(viewport.clientWidth / cols, viewport.clientHeight / rows);
  const stage = $("stage");
  stage.style.width = `${cols * page.base}px`;
  stage.style.height = `${rows * page.base}px`;
  page.view = { scale: 1, x: 0, y: 0 };
  applyView();
}

function applyView() {
  const v = page.view;
  $("stage").style.transform = `translate(${v.x}px, ${v.y}px) scale(${v.scale})`;
}

function setupZoom() {
  const viewport = $("viewport");
  viewport.addEventListener("wheel", (event) => {
    event.preventDefault();
    const rect = viewport.getBoundingClientRect();
    const mx = event.clientX - rect.left, my = event.clientY - rect.top;
    const v = page.view;
    const factor = Math.exp(-event.deltaY * 0.0015);
    const scale = Math.min(40, Math.max(1, v.scale * factor));
    // keep the point under the cursor where it is
    v.x = mx - (mx - v.x) * (scale / v.scale);
    v.y = my - (my - v.y) * (scale / v.scale);
    v.scale = scale;
    applyView();
  }, { passive: false });
  let drag = null;
  viewport.addEventListener("mousedown", (event) => { drag = { x: event.clientX, y: event.clientY, vx: page.view.x, vy: page.view.y }; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (event) => {
    if (!drag) return;
    page.view.x = drag.vx + event.clientX - drag.x;
    page.view.y = drag.vy + event.clientY - drag.y;
    applyView();
  });
  $("reset-view").addEventListener("click", () => { page.view = { scale: 1, x: 0, y: 0 }; applyView(); });
  for (const id of ["level", "width"]) {
    $(id).addEventListener("input", () => { $("auto-window").checked = false; redraw(); });
  }
  $("auto-window").addEventListener("change", redraw);
}

function redraw() {
  const view = page.frames.get(page.shown);
  if (view && page.pixels) drawSlice(view);
}

// ---- time plots --------------------------------------------------------------------------------
// On the images' acquisition time (the record's t), in time order: the last two minutes of it, or
// all of it while shorter (at least 1 s, the newest at the right edge). Each frame is a point, and
// a line joins points JOIN_PX or more apart, so a burst stays a column of points.
function drawPlots() {
  const points = page.history;
  if (!points.length) return;
  let newest = -Infinity, oldest = Infinity;
  for (const p of points) { newest = Math.max(newest, p.t); oldest = Math.min(oldest, p.t); }
  const span = Math.max(newest - Math.max(oldest, newest - PLOT_SPAN_S), 1);
  const t0 = newest - span;
  const recent = points.filter((p) => p.t >= t0).sort((a, b) => a.t - b.t || a.frame - b.frame);
  // the fused pose first: on a still frame it lies on the slices' points, which stay readable on top
  for (const key of PLOTS) drawPlot($(`plot-${key}`), recent, [[`fused_${key}`, "#52d273", [4, 3]], [key, "#9fc4ff", []]], t0, newest);
  drawPlot($("plot-correction"), recent, [["correction_mm", "#ffd24a", []], ["correction_deg", "#ffa060", [4, 3]]], t0, newest);
}

function drawPlot(canvas, points, series, t0, t1) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr)) { canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr); }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  const drawn = page.plotted[canvas.id] = {};
  const values = [];
  for (const [key] of series) for (const p of points) if (p[key] !== null && p.published) values.push(p[key]);
  const left = 48, right = 6, top = 6, bottom = 14;
  const x = (t) => left + (w - left - right) * (t - t0) / (t1 - t0);
  // refused frames: red ticks along the bottom
  ctx.fillStyle = "#ff5a5a";
  for (const p of points) if (!p.ok) ctx.fillRect(x(p.t) - 1, h - bottom + 2, 2, bottom - 4);
  if (!values.length) return;
  let lo = Math.min(...values), hi = Math.max(...values);
  if (hi - lo < 0.2) { const m = (hi + lo) / 2; lo = m - 0.1; hi = m + 0.1; }
  const y = (v) => top + (h - top - bottom) * (hi - v) / (hi - lo);
  ctx.fillStyle = "#9aa4ae"; ctx.font = "11px system-ui, sans-serif";
  ctx.fillText(hi.toFixed(2), 2, top + 9);
  ctx.fillText(lo.toFixed(2), 2, h - bottom);
  ctx.strokeStyle = "#2c3238"; ctx.beginPath(); ctx.moveTo(left, top); ctx.lineTo(left, h - bottom); ctx.lineTo(w - right, h - bottom); ctx.stroke();
  for (const [key, colour, dash] of series) {
    const xy = [];
    // the line runs from point to point JOIN_PX apart at least (the ones between are points only);
    // a frame without this value (refused, direction undefined) breaks it
    let lines = 0, anchor = null;
    ctx.strokeStyle = colour; ctx.fillStyle = colour; ctx.setLineDash(dash); ctx.lineWidth = 1.5;
    ctx.beginPath();
    for (const p of points) {
      if (p[key] === null || !p.published) { anchor = null; continue; }
      const here = [x(p.t), y(p[key])];
      xy.push(here);
      if (!anchor) { anchor = here; continue; }
      if (here[0] - anchor[0] >= JOIN_PX) { ctx.moveTo(...anchor); ctx.lineTo(...here); lines += 1; anchor = here; }
    }
    ctx.stroke();
    for (const [px, py] of xy) { ctx.beginPath(); ctx.arc(px, py, 2, 0, 2 * Math.PI); ctx.fill(); }
    drawn[key] = { points: xy, lines };
  }
  ctx.setLineDash([]);
}

setupZoom();
connect();
