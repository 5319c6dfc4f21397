// scanrig correspondence editor: three views of one expression and the tools that edit its
// <name>.edits.json (occlusion polygons, pins) and <name>.landmarks.json.
//
// Coordinates: the server speaks map pixels (x, y) (pixel centres at integers) for landmarks and
// normalised (u, v) = ((x + 0.5) / W, (y + 0.5) / H) for edits, as the edits file does.  The page
// draws in "image space" (u * W, v * H), so a map image is drawn at (0, 0) with size W x H, and a
// canvas pixel is image space times `view.scale` plus `view.t`.  The three canvases share one view.

const $ = (id) => document.getElementById(id);
const hook = (window.scanrig = { ready: false, error: null, state: null, session: null, busy: 0 });

const S = {
  session: null, name: null, state: null, tool: "pin", pending: null, drag: null,
  images: {}, diff: null, blink: false, view: { scale: 1, tx: 0, ty: 0 }, queue: Promise.resolve(),
};

// ---------------------------------------------------------------------------------- server calls
async function getJSON(path) {
  const r = await fetch(path, { cache: "no-store" });
  const doc = await r.json();
  if (!r.ok) throw new Error(doc.error || `${path}: HTTP ${r.status}`);
  return doc;
}

async function post(path, body = {}) {
  hook.busy++;
  try {
    const r = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
    const doc = await r.json();
    return { ok: r.ok, doc };
  } finally { hook.busy--; }
}

function loadImage(path) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error(`cannot load ${path}`));
    img.src = `${path}?t=${Date.now()}`;
  });
}

// ------------------------------------------------------------------------------------- geometry
const W = () => S.session.width, H = () => S.session.height;
const uvToImg = ([u, v]) => [u * W(), v * H()];
const imgToUv = ([x, y]) => [Math.min(1, Math.max(0, x / W())), Math.min(1, Math.max(0, y / H()))];
const pxToImg = ([x, y]) => [x + 0.5, y + 0.5];
const imgToPx = ([x, y]) => [x - 0.5, y - 0.5];

function canvasPoint(canvas, e) {
  const r = canvas.getBoundingClientRect();
  return [(e.clientX - r.left) * canvas.width / r.width, (e.clientY - r.top) * canvas.height / r.height];
}
const toImg = ([cx, cy]) => [(cx - S.view.tx) / S.view.scale, (cy - S.view.ty) / S.view.scale];
const toCanvas = ([ix, iy]) => [ix * S.view.scale + S.view.tx, iy * S.view.scale + S.view.ty];

// Page (client) coordinates of map pixel (x, y) in a pane: for tests and scripts.
hook.mapToClient = (pane, x, y) => {
  const c = $(pane), r = c.getBoundingClientRect();
  const [cx, cy] = toCanvas(pxToImg([x, y]));
  return { x: r.left + cx * r.width / c.width, y: r.top + cy * r.height / c.height };
};

// Canvas backing stores at the displayed size (crisp when zoomed); the view keeps its map point at the centre.
function resize() {
  const c0 = $("target"), old = c0.width;
  const size = Math.max(64, Math.round(c0.clientWidth * (window.devicePixelRatio || 1)));
  if (size === old) return;
  for (const id of ["target", "source", "compare"]) { $(id).width = size; $(id).height = size; }
  const k = size / old;
  S.view = { scale: S.view.scale * k, tx: S.view.tx * k, ty: S.view.ty * k };
  draw();
}

function fit() {
  const c = $("target");
  S.view = { scale: Math.min(c.width / W(), c.height / H()), tx: 0, ty: 0 };
  draw();
}

// ---------------------------------------------------------------------------------------- state
function edits() { return structuredClone(S.state.edits); }
function landmarks() { return structuredClone(S.state.landmarks); }

function setState(doc) {
  S.state = doc;
  hook.state = doc;
  $("undo").disabled = !doc.can_undo;
  $("redo").disabled = !doc.can_redo;
  $("save").disabled = !!doc.error;
  const err = doc.error || doc.solve_error;
  $("error").textContent = err || "";
  const sol = doc.solve;
  $("status").textContent = sol
    ? `re-solved in ${sol.seconds.toFixed(2)} s · flow confidence ${sol.confidence_mean.toFixed(3)} · filled ` +
      `${(100 * sol.filled_fraction).toFixed(1)} % · pins ${sol.pins.count} (max residual ${sol.pins.residual_max_px.toFixed(2)} px)` +
      ` · ${doc.dirty ? "unsaved edits" : "saved"}`
    : (err ? "cannot solve this expression" : "");
}

async function refreshImages({ source = false } = {}) {
  const base = `/api/expr/${S.name}`;
  if (!S.state.solve) {
    S.images.warped = S.images.confidence = S.images.filled = null; S.diff = null; draw();
    await updatePreview();
    return;
  }
  const jobs = [loadImage(`${base}/warped.png`), loadImage(`${base}/confidence.png`), loadImage(`${base}/filled.png`)];
  if (source || !S.images.source) jobs.push(loadImage(`${base}/source.png`));
  const [warped, confidence, filled, src] = await Promise.all(jobs);
  Object.assign(S.images, { warped, confidence, filled });
  if (src) S.images.source = src;
  S.diff = difference(S.images.neutral, warped);
  draw();
  await updatePreview();
}

// The 3D preview follows the last solve (the page works without it when three.js is missing).
async function updatePreview() {
  if (!S.preview) return;
  try {
    if (S.state.solve) await S.preview.update(S.name, S.state.solve.version);
    else S.preview.clear();
  } catch (e) {
    $("preview-legend").textContent = `(preview failed: ${e})`;
    hook.previewError = String(e);
  }
}

async function startPreview() {
  if (!S.session.preview) { $("preview-legend").textContent = "(three.js not installed: run make setup)"; return; }
  try {
    const { createPreview } = await import("/static/preview3d.js");
    S.preview = hook.preview = await createPreview($("preview"), $("preview-legend"));
  } catch (e) {
    $("preview-legend").textContent = `(unavailable: ${e})`;
    hook.previewError = `${e}\n${e.stack}`;
  }
}

function difference(a, b) {
  const w = W(), h = H();
  const read = (img) => { const c = new OffscreenCanvas(w, h), x = c.getContext("2d"); x.drawImage(img, 0, 0); return x.getImageData(0, 0, w, h); };
  const pa = read(a), pb = read(b), out = new ImageData(w, h);
  for (let i = 0; i < pa.data.length; i += 4) {
    const ok = pa.data[i + 3] > 0 && pb.data[i + 3] > 0;
    for (let k = 0; k < 3; k++) out.data[i + k] = ok ? Math.min(255, 3 * Math.abs(pa.data[i + k] - pb.data[i + k])) : 0;
    out.data[i + 3] = ok ? 255 : 0;
  }
  const c = new OffscreenCanvas(w, h);
  c.getContext("2d").putImageData(out, 0, 0);
  return c;
}

// Every change goes through here, one at a time: the server validates, re-solves and answers the state.
function run(action, body) {
  S.queue = S.queue.then(async () => {
    const landmarksBefore = JSON.stringify(S.state && S.state.landmarks);
    const { ok, doc } = await post(`/api/expr/${S.name}/${action}`, body);
    if (!ok) {
      if (doc.state) setState(doc.state);  // the unchanged state (undoes any preview of the refused edit)
      $("error").textContent = doc.error;
      hook.lastError = doc.error;
      draw();
      return;
    }
    hook.lastError = null;
    setState(doc);
    await refreshImages({ source: action === "reload" || JSON.stringify(doc.landmarks) !== landmarksBefore });
  }).catch((e) => { $("error").textContent = String(e); hook.lastError = String(e); });
  return S.queue;
}
hook.run = run;

const commit = (ed, lm) => run("edits", { edits: ed, ...(lm ? { landmarks: lm } : {}) });

async function selectExpression(name) {
  S.name = name;
  S.pending = null;
  S.images.source = null;
  hook.ready = false;
  await run("solve", {});
  hook.ready = true;
}

// -------------------------------------------------------------------------------------- drawing
function drawPolygons(ctx, polys, colour) {
  ctx.fillStyle = colour;
  for (const poly of polys) {
    ctx.beginPath();
    poly.forEach((p, i) => { const [x, y] = uvToImg(p); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.closePath();
    ctx.fill();
  }
}

function dot(ctx, [x, y], r, colour) {
  ctx.fillStyle = colour;
  ctx.beginPath();
  ctx.arc(x, y, r / S.view.scale, 0, 2 * Math.PI);
  ctx.fill();
}

function label(ctx, [x, y], text, colour) {
  ctx.fillStyle = colour;
  ctx.font = `${11 / S.view.scale}px sans-serif`;
  ctx.fillText(text, x + 4 / S.view.scale, y - 4 / S.view.scale);
}

function drawPins(ctx, side) {
  S.state.edits.pins.forEach((pin, k) => {
    const p = uvToImg(pin[side]);
    dot(ctx, p, 4, "#ffd400");
    label(ctx, p, String(k + 1), "#ffd400");
  });
}

function drawQuality(ctx) {
  if ($("show-conf").checked && S.images.confidence) { ctx.globalAlpha = 0.55; ctx.drawImage(S.images.confidence, 0, 0); ctx.globalAlpha = 1; }
  if ($("show-filled").checked && S.images.filled) ctx.drawImage(S.images.filled, 0, 0);
}

function pane(id, paint) {
  const c = $(id), ctx = c.getContext("2d");
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.clearRect(0, 0, c.width, c.height);
  ctx.setTransform(S.view.scale, 0, 0, S.view.scale, S.view.tx, S.view.ty);
  ctx.imageSmoothingEnabled = S.view.scale < 2;
  paint(ctx);
}

function draw() {
  if (!S.state || !S.session) return;
  const showLm = $("show-lm").checked;
  const nlm = S.session.neutral_landmarks, lm = S.state.landmarks || [], usable = S.state.usable || [];
  pane("target", (ctx) => {
    if (S.images.neutral) ctx.drawImage(S.images.neutral, 0, 0);
    drawQuality(ctx);
    drawPolygons(ctx, S.state.edits.occlusion.target, "rgba(255,40,40,0.5)");
    if (showLm) nlm.forEach((p, i) => p && dot(ctx, pxToImg(p), 2.5, lm[i] ? "#3cf" : "#357"));
    drawPins(ctx, "target");
  });
  pane("source", (ctx) => {
    if (S.images.source) ctx.drawImage(S.images.source, 0, 0);
    drawPolygons(ctx, S.state.edits.occlusion.source, "rgba(255,40,40,0.5)");
    if (showLm) lm.forEach((p, i) => p && dot(ctx, pxToImg(p), 2.5, usable[i] ? "#f90" : "#864"));
    drawPins(ctx, "source");
    if (S.pending) dot(ctx, uvToImg(S.pending), 5, "#fff");
  });
  pane("compare", (ctx) => {
    const mode = $("mode").value, n = S.images.neutral, w = S.images.warped;
    if (mode === "neutral" || (mode === "blink" && S.blink) || (mode === "overlay" && n)) n && ctx.drawImage(n, 0, 0);
    if (w && (mode === "warped" || (mode === "blink" && !S.blink))) ctx.drawImage(w, 0, 0);
    if (w && mode === "overlay") { ctx.globalAlpha = $("mix").value / 100; ctx.drawImage(w, 0, 0); ctx.globalAlpha = 1; }
    if (mode === "difference" && S.diff) ctx.drawImage(S.diff, 0, 0);
    drawQuality(ctx);
    if (showLm) nlm.forEach((p) => p && dot(ctx, pxToImg(p), 2, "#3cf"));
    drawPins(ctx, "target");
  });
}

// -------------------------------------------------------------------------------------- tools
function nearest(points, p, maxCanvasPx = 10) {
  let best = -1, bestD = (maxCanvasPx / S.view.scale) ** 2;
  points.forEach((q, i) => {
    if (!q) return;
    const d = (q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2;
    if (d <= bestD) { best = i; bestD = d; }
  });
  return best;
}

function brushRadius() { return Number($("brush").value); }  // map pixels

function dab([x, y]) {  // a brush dab as a 16-gon, normalised coordinates
  const r = brushRadius(), out = [];
  for (let k = 0; k < 16; k++) out.push(imgToUv([x + r * Math.cos(k * Math.PI / 8), y + r * Math.sin(k * Math.PI / 8)]));
  return out;
}

function erase(polys, p) {
  const r2 = brushRadius() ** 2;
  return polys.filter((poly) => !poly.some((q) => { const [x, y] = uvToImg(q); return (x - p[0]) ** 2 + (y - p[1]) ** 2 <= r2; }));
}

function onDown(id, e) {
  if (!S.state || S.state.error) return;
  const c = $(id), cp = canvasPoint(c, e), p = toImg(cp);
  c.setPointerCapture(e.pointerId);
  if (S.tool === "pan" || e.button === 1) { S.drag = { kind: "pan", last: cp }; return; }
  const side = id === "source" ? "source" : "target";
  if (S.tool === "pin") {
    if (id === "source") { S.pending = imgToUv(p); draw(); }
    else if (S.pending) { const ed = edits(); ed.pins.push({ source: S.pending, target: imgToUv(p) }); S.pending = null; commit(ed); }
    return;
  }
  if (S.tool === "pin-move") {  // drag one end of a pin: its source on the expression, its target elsewhere
    const k = nearest(S.state.edits.pins.map((pin) => uvToImg(pin[side])), p);
    if (k >= 0) S.drag = { kind: "pin", index: k, side, edits: edits() };
    return;
  }
  if (S.tool === "pin-delete") {
    const k = nearest(S.state.edits.pins.map((pin) => uvToImg(pin[side])), p);
    if (k >= 0) { const ed = edits(); ed.pins.splice(k, 1); commit(ed); }
    return;
  }
  if ((S.tool === "paint" || S.tool === "erase") && id !== "compare") {
    S.drag = { kind: S.tool, side, edits: edits(), last: p };
    if (S.tool === "paint") S.drag.edits.occlusion[side].push(dab(p));
    else S.drag.edits.occlusion[side] = erase(S.drag.edits.occlusion[side], p);
    S.state = { ...S.state, edits: S.drag.edits };
    draw();
    return;
  }
  if (id !== "source" || !S.state.landmarks) return;
  const lmImg = S.state.landmarks.map((q) => q && pxToImg(q));
  if (S.tool === "lm-move") {
    const i = nearest(lmImg, p);
    if (i >= 0) S.drag = { kind: "lm", index: i, lm: landmarks() };
  } else if (S.tool === "lm-delete") {
    const i = nearest(lmImg, p);
    if (i >= 0) { const lm = landmarks(); lm[i] = null; commit(null, lm); }
  } else if (S.tool === "lm-add") {
    const lm = landmarks(), i = lm.findIndex((q, k) => !q && S.session.neutral_landmarks[k]);
    if (i >= 0) { lm[i] = imgToPx(p); commit(null, lm); }
  }
}

function onMove(id, e) {
  if (!S.drag) return;
  const cp = canvasPoint($(id), e), p = toImg(cp), d = S.drag;
  if (d.kind === "pan") {
    S.view.tx += cp[0] - d.last[0]; S.view.ty += cp[1] - d.last[1]; d.last = cp;
  } else if (d.kind === "lm") {
    d.lm[d.index] = imgToPx(p);
    S.state = { ...S.state, landmarks: d.lm };
  } else if (d.kind === "pin") {
    d.edits.pins[d.index][d.side] = imgToUv(p);
    S.state = { ...S.state, edits: d.edits };
  } else if (Math.hypot(p[0] - d.last[0], p[1] - d.last[1]) >= brushRadius() / 2) {
    if (d.kind === "paint") d.edits.occlusion[d.side].push(dab(p));
    else d.edits.occlusion[d.side] = erase(d.edits.occlusion[d.side], p);
    d.last = p;
    S.state = { ...S.state, edits: d.edits };
  }
  draw();
}

function onUp() {
  const d = S.drag;
  S.drag = null;
  if (!d) return;
  if (d.kind === "lm") commit(null, d.lm);
  else if (d.kind === "pin") commit(d.edits);
  else if (d.kind === "paint" || d.kind === "erase") commit(d.edits);
}

function onWheel(id, e) {
  e.preventDefault();
  const cp = canvasPoint($(id), e), p = toImg(cp);
  const f = Math.exp(-e.deltaY * 0.0015);
  S.view.scale = Math.min(64, Math.max(0.2, S.view.scale * f));
  S.view.tx = cp[0] - p[0] * S.view.scale;
  S.view.ty = cp[1] - p[1] * S.view.scale;
  draw();
}

function setTool(tool) {
  S.tool = tool;
  S.pending = null;
  document.querySelectorAll("#tools button").forEach((b) => b.classList.toggle("on", b.dataset.tool === tool));
  draw();
}

// ------------------------------------------------------------------------------------- start-up
async function main() {
  S.session = hook.session = await getJSON("/api/session.json");
  for (const name of S.session.names) {
    const o = document.createElement("option");
    o.value = o.textContent = name + (S.session.errors[name] ? " (error)" : "");
    o.value = name;
    $("expr").appendChild(o);
  }
  for (const id of ["target", "source", "compare"]) {
    const c = $(id);
    c.addEventListener("pointerdown", (e) => onDown(id, e));
    c.addEventListener("pointermove", (e) => onMove(id, e));
    c.addEventListener("pointerup", onUp);
    c.addEventListener("wheel", (e) => onWheel(id, e), { passive: false });
  }
  document.querySelectorAll("#tools button").forEach((b) => b.addEventListener("click", () => setTool(b.dataset.tool)));
  $("brush").addEventListener("input", () => { $("brush-px").textContent = $("brush").value; });
  for (const id of ["mode", "mix", "show-conf", "show-filled", "show-lm"]) $(id).addEventListener("input", draw);
  $("undo").addEventListener("click", () => run("undo", {}));
  $("redo").addEventListener("click", () => run("redo", {}));
  $("save").addEventListener("click", () => run("save", {}));
  $("reload").addEventListener("click", () => run("reload", {}));
  $("fit").addEventListener("click", fit);
  $("expr").addEventListener("change", () => selectExpression($("expr").value));
  if (S.session.rebuild) {
    $("rebuild").hidden = false;
    $("rebuild").addEventListener("click", async () => {
      $("status").textContent = "rebuilding the rig…";
      const { ok, doc } = await post("/api/rebuild", {});
      $("status").textContent = ok ? doc.message : "";
      if (!ok) $("error").textContent = doc.error;
    });
  }
  document.addEventListener("keydown", (e) => {
    if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === "z") { e.preventDefault(); run(e.shiftKey ? "redo" : "undo", {}); }
    if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === "y") { e.preventDefault(); run("redo", {}); }
  });
  setInterval(() => { if ($("mode").value === "blink") { S.blink = !S.blink; draw(); } }, 500);
  window.addEventListener("resize", resize);
  resize();
  S.images.neutral = await loadImage("/api/neutral.png");
  await startPreview();
  setTool("pin");
  fit();
  if (!S.session.names.length) throw new Error("no expression in this scans folder");
  await selectExpression(S.session.names[0]);
  fit();
}

main().catch((e) => { hook.error = String(e); $("error").textContent = String(e); });
