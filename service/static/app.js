// urbanlight demo page: one ES module, no dependencies, no build step.
// It talks to the service it is served by (relative URLs): GET v1/model, POST v1/estimate, POST v1/render.
// Conventions (SPEC §2): pixel positions in the uploaded image's pixels, integers at pixel centres; azimuth 0° =
// camera forward, +90° = right, in (−180°, 180°]; the sky dome is 128×32 equirectangular, zenith on top.

const $ = (id) => document.getElementById(id);
const PAGE_MAX_POINTS = 8;
const ESTIMATE_OUTPUTS = "global,local,visibility,sh,previews,sky_dome,panoramas";
const RENDER_OUTPUTS = ["sky_dome", "panoramas", "sh", "previews", "sun_light"];
const FRAME = "lighting frame: z up (gravity), y = camera forward projected on the horizontal plane, x = camera " +
  "right; azimuth 0 = ahead, +90 = right; panoramas equirectangular, row 0 at the zenith, camera-forward at the centre";

const state = {
  model: null, limits: null,
  file: null, url: null, W: 0, H: 0,
  points: [], suggested: false,
  est: null, estPoints: "", estRtt: 0,
  codes: null, skySource: "",
  current: null,          // {sun: {azimuth_deg, elevation_deg} | null, edited, render}
  cursor: { u: 0.5, v: 0.5 },
  busy: false, rendering: false, pendingRender: null, keyTimer: 0, dragging: false, domeSun: null,
};

// ------------------------------------------------------------------ API and error messages
class ApiError extends Error {
  constructor(status, body, retryAfter) {
    super(typeof body?.detail === "string" ? body.detail : `HTTP ${status}`);
    this.status = status; this.body = body || {}; this.retryAfter = retryAfter;
  }
}

async function api(path, opts = {}) {
  let r;
  try {
    r = await fetch(path, opts);
  } catch (e) {
    throw new ApiError(0, { error: "network", detail: `no answer from the service (${e.message}); is it running?` });
  }
  const text = await r.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch { body = null; }
  if (!r.ok) {
    throw new ApiError(r.status, body && typeof body === "object" ? body
      : { error: "http_error", detail: (text || r.statusText || "").slice(0, 400) }, r.headers.get("Retry-After"));
  }
  return body;
}

const LEADS = {
  0: "Cannot reach the service",
  400: "The request was malformed",
  404: "Not found",
  405: "This method is not allowed here",
  406: "The service cannot answer in the requested format",
  408: "The request took too long",
  409: "Conflict",
  413: "The photo is too large",
  415: "Unsupported file type",
  422: "The service could not use this input",
  429: "Too many requests",
  503: "The service is busy",
};

function mb(n) { return `${(n / 1048576).toFixed(n < 10485760 ? 1 : 0)} MB`; }

function explain(err) {
  if (!(err instanceof ApiError)) {
    return { title: "Something went wrong in the page", detail: String(err?.message ?? err), items: [] };
  }
  const s = err.status, b = err.body;
  const kind = b.error || "error";
  let lead = LEADS[s] ?? (s >= 500 ? "The service failed (a bug, not your input)"
    : s >= 400 ? "The service refused the request" : "Unexpected answer");
  let detail = typeof b.detail === "string" ? b.detail : JSON.stringify(b.detail ?? "");
  const items = Array.isArray(b.errors) ? b.errors.map((e) => `${(e.loc || []).join(".") || "request"}: ${e.msg}`) : [];
  if (s === 413 && state.limits) {
    const size = state.file ? ` (${state.file.name}: ${mb(state.file.size)})` : "";
    detail = `This server accepts requests up to ${mb(state.limits.max_body_bytes)}${size}. ` +
      `Choose a smaller photo or save it as JPEG. Service: ${detail}`;
  } else if (s === 503) {
    detail = `${detail}${err.retryAfter ? ` — try again in ${err.retryAfter} s` : ""}`;
  } else if (s === 422 && kind === "invalid_request" && items.length) {
    detail = "";
  }
  return { title: s ? `${lead} (HTTP ${s}, ${kind})` : lead, detail, items };
}

function showError(err, context = "") {
  const e = explain(err);
  $("error-title").textContent = context ? `${context}: ${e.title}` : e.title;
  const d = $("error-detail");
  d.textContent = e.detail;
  if (e.items.length) {
    const ul = document.createElement("ul");
    for (const it of e.items) { const li = document.createElement("li"); li.textContent = it; ul.append(li); }
    d.append(ul);
  }
  $("error").hidden = false;
  $("error").dataset.status = err instanceof ApiError ? String(err.status) : "page";
  $("error").scrollIntoView({ block: "nearest" });
}

function clearError() { $("error").hidden = true; }

function status(msg, busy = false) {
  const s = $("status");
  s.textContent = msg;
  s.classList.toggle("busy", busy);
}

// ------------------------------------------------------------------ small helpers
const clamp = (v, a, b) => Math.min(b, Math.max(a, v));
const round1 = (v) => Math.round(v * 10) / 10;
const fmtDeg = (v) => `${(Math.round(v * 10) / 10).toFixed(1)}°`;
const fmtMs = (v) => (v < 10 ? v.toFixed(1) : Math.round(v).toString());
const numName = (v) => String(Number(v));  // 10 -> "10", 10.5 -> "10.5" (as the CLI's local_{x}_{y}.exr)
const png = (b64) => `data:image/png;base64,${b64}`;

function loadImg(img, src) {
  return new Promise((resolve, reject) => {
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error("the browser cannot decode this image"));
    img.src = src;
  });
}

function maxPoints() {
  return Math.min(PAGE_MAX_POINTS, state.limits?.max_pixels_per_request ?? PAGE_MAX_POINTS);
}

function setBusy(busy) {
  state.busy = busy;
  $("estimate").disabled = busy || !state.file;
  for (const id of ["render-sun", "render-date", "no-sun"]) $(id).disabled = busy;
}

// ------------------------------------------------------------------ model card
async function loadModel() {
  try {
    const card = await api("v1/model");
    state.model = card.model; state.limits = card.limits;
    const sel = $("quality");
    sel.textContent = "";
    const info = Object.fromEntries((card.modes || []).map((m) => [m.name, m]));
    for (const q of card.qualities) {
      const o = document.createElement("option");
      o.value = q; o.textContent = q;
      if (info[q]) o.title = info[q].description;
      if (q === card.model.quality) { o.selected = true; o.title = `the default mode. ${o.title}`; }
      sel.append(o);
    }
    const badge = $("model-badge");
    badge.textContent = `${card.model.name} · preset ${card.model.preset} · ${(card.parameters / 1e6).toFixed(2)} M ` +
      "parameters ";
    if (card.model.random_weights) {
      const w = document.createElement("span");
      w.className = "warn";
      w.textContent = "· random weights: the plumbing works, the lighting is meaningless";
      badge.append(w);
    }
    $("max-points").textContent = String(maxPoints());
  } catch (e) {
    $("model-badge").textContent = "service not reachable";
    showError(e, "Loading the model card");
  }
}

// ------------------------------------------------------------------ photo and points
async function setPhoto(file) {
  if (!file) return;
  clearError();
  state.file = file; state.est = null; state.codes = null; state.current = null;
  $("results").hidden = true; $("points-section").hidden = true; $("sun-dial").hidden = true;
  $("sun-card").hidden = true;
  $("vis-overlay").hidden = true;
  if (state.url) URL.revokeObjectURL(state.url);
  state.url = URL.createObjectURL(file);
  try {
    await loadImg($("photo-img"), state.url);
  } catch {
    // The browser cannot show it; let the service say what is wrong with it (or estimate it anyway).
    $("stage").hidden = true; $("drop").classList.remove("has-photo");
    state.W = state.H = 0; state.points = [];
    drawPoints();
    status(`The browser cannot display ${file.name}; asking the service…`, true);
    setBusy(false);
    await runEstimate();
    return;
  }
  state.W = $("photo-img").naturalWidth; state.H = $("photo-img").naturalHeight;
  $("stage").hidden = false; $("drop").classList.add("has-photo");
  suggestPoints();
  setBusy(false);
  $("suggest").disabled = false; $("clear-points").disabled = false;
  status(`${file.name}: ${state.W}×${state.H}. Click points (or keep the suggested ones), then Estimate lighting.`);
}

function suggestPoints() {
  const { W, H } = state;
  state.points = [[0.3, 0.8], [0.7, 0.8]].map(([u, v]) => ({ x: Math.round(u * W), y: Math.round(v * H) }));
  state.suggested = true;
  drawPoints(); markStale();
}

function addPointAt(u, v) {
  if (!state.W) return;
  if (state.suggested) { state.points = []; state.suggested = false; }
  if (state.points.length >= maxPoints()) {
    status(`At most ${maxPoints()} points on this page; remove one first.`);
    return;
  }
  const x = clamp(round1(u * state.W - 0.5), -0.5, state.W - 0.5);
  const y = clamp(round1(v * state.H - 0.5), -0.5, state.H - 0.5);
  state.points.push({ x, y });
  drawPoints();
  markStale(`Point ${state.points.length} at (${x}, ${y}).`);
}

function removePoint(i) {
  state.points.splice(i, 1);
  state.suggested = false;
  drawPoints();
  markStale(`Point removed; ${state.points.length} left.`);
}

function pointsKey() { return JSON.stringify(state.points.map((p) => [p.x, p.y])); }

function drawPoints() {
  const layer = $("points-layer");
  layer.textContent = "";
  const classes = state.est && pointsKey() === state.estPoints ? (state.est.pixels || []).map((p) => p.visibility_class)
    : [];
  state.points.forEach((p, i) => {
    const b = document.createElement("button");
    b.type = "button";
    b.className = `pt${state.suggested ? " suggested" : ""}${classes[i] ? ` ${classes[i]}` : ""}`;
    b.style.left = `${((p.x + 0.5) / state.W) * 100}%`;
    b.style.top = `${((p.y + 0.5) / state.H) * 100}%`;
    b.textContent = String(i + 1);
    const what = state.suggested ? "suggested point" : "point";
    b.setAttribute("aria-label", `${what} ${i + 1} at (${p.x}, ${p.y})${classes[i] ? `, ${classes[i]}` : ""}; ` +
      "press to remove");
    b.title = `${what} ${i + 1} (${p.x}, ${p.y}): click to remove`;
    b.addEventListener("click", (e) => { e.stopPropagation(); removePoint(i); $("stage").focus(); });
    layer.append(b);
  });
}

function markStale(msg = "") {
  const stale = state.est && pointsKey() !== state.estPoints;
  const text = `${msg}${msg && stale ? " " : ""}${stale ? "Points changed: press Estimate lighting to update the results." : ""}`;
  if (text) status(text);
}

function drawCrosshair() {
  const c = $("crosshair");
  c.style.left = `${state.cursor.u * 100}%`;
  c.style.top = `${state.cursor.v * 100}%`;
}

// ------------------------------------------------------------------ estimate
async function runEstimate() {
  if (!state.file || state.busy) return;
  clearError();
  const pts = state.points.map((p) => [p.x, p.y]);
  const fd = new FormData();
  fd.append("image", state.file, state.file.name || "photo");
  fd.append("pixels", JSON.stringify(pts));
  fd.append("outputs", ESTIMATE_OUTPUTS);
  fd.append("fit", $("fit").value);
  if ($("quality").value) fd.append("quality", $("quality").value);
  setBusy(true);
  status(`Estimating the lighting${pts.length ? ` at ${pts.length} point${pts.length > 1 ? "s" : ""}` : ""}…`, true);
  const t0 = performance.now();
  try {
    const est = await api("v1/estimate", { method: "POST", body: fd });
    state.est = est; state.estPoints = JSON.stringify(pts); state.estRtt = performance.now() - t0;
    showEstimate();
    status(`Done: ${pts.length} point${pts.length === 1 ? "" : "s"} in ${fmtMs(state.estRtt)} ms ` +
      `(server ${fmtMs(est.timing_ms.total)} ms).`);
  } catch (e) {
    status("");
    showError(e, "Estimate");
  } finally {
    setBusy(false);
  }
}

function showEstimate() {
  const est = state.est, g = est.global;
  state.codes = {
    sky_code: g.sky_code, sun_code: g.sun_code, sun_irradiance: g.sun_irradiance ?? null,
    local_codes: (est.pixels || []).map((p) => p.local_code),
    // each point's sun weight (SPEC 2.3): lit 1, shadowed 0, uncertain its probability of being lit
    sun_weight: (est.pixels || []).map((p) => (p.visibility_class === "lit" ? 1 :
      p.visibility_class === "shadowed" ? 0 : Math.min(1, Math.max(0, p.sun_visibility)))),
  };
  state.skySource = "";
  $("sky-source").textContent = "sky from the first photo";
  state.current = { sun: g.sun ? { azimuth_deg: g.sun.azimuth_deg, elevation_deg: g.sun.elevation_deg } : null,
    edited: false, render: null };
  $("results").hidden = false; $("sun-card").hidden = false;
  $("reset").disabled = true;
  $("dome-state").textContent = "estimated";
  drawSunSummary(g);
  drawDial(state.current.sun, false, g.no_sun_probability);
  drawDome(g.sky_dome_png, state.current.sun, g.sun ? g.sun.top_k : []);
  setSunInputs(state.current.sun ?? { azimuth_deg: 0, elevation_deg: 30 });
  drawVisibility(est.visibility, est.image.fit);
  drawPointCards(est.pixels || []);
  drawPoints();
  drawDownloads();
  drawTimings();
}

function drawSunSummary(g) {
  const p = g.no_sun_probability;
  const s = g.sun;
  $("sun-summary").textContent = s
    ? `Azimuth ${fmtDeg(s.azimuth_deg)}, elevation ${fmtDeg(s.elevation_deg)} · no-sun probability ${p.toFixed(3)}`
    : `No sun (overcast, hidden or set): no-sun probability ${p.toFixed(3)}`;
  $("nosun-bar").style.width = `${clamp(p, 0, 1) * 100}%`;
  const tb = $("topk");
  tb.textContent = "";
  const rows = s ? s.top_k : [];
  if (!rows.length) {
    const tr = tb.insertRow(); const td = tr.insertCell(); td.colSpan = 4; td.textContent = "no sun candidates";
  }
  rows.forEach((c, i) => {
    const tr = tb.insertRow();
    for (const v of [String(i + 1), fmtDeg(c.azimuth_deg), fmtDeg(c.elevation_deg), c.probability.toFixed(4)]) {
      tr.insertCell().textContent = v;
    }
  });
}

function drawDial(sun, edited, noSunP) {
  const fig = $("sun-dial");
  fig.hidden = !state.W;
  fig.classList.toggle("no-sun", !sun);
  const arrow = $("sun-arrow");
  arrow.classList.toggle("edited", !!edited);
  if (sun) {
    const az = sun.azimuth_deg, el = clamp(sun.elevation_deg, 0, 90);
    const rad = (az * Math.PI) / 180;
    arrow.setAttribute("transform", `rotate(${az.toFixed(2)})`);
    arrow.dataset.azimuth = String(az);
    const r = 50 * (1 - el / 90);
    $("sun-dot").setAttribute("cx", (Math.sin(rad) * r).toFixed(2));
    $("sun-dot").setAttribute("cy", (-Math.cos(rad) * r).toFixed(2));
    const e = (el * Math.PI) / 180;
    $("el-ray").setAttribute("x2", (50 * Math.cos(e)).toFixed(2));
    $("el-ray").setAttribute("y2", (-50 * Math.sin(e)).toFixed(2));
    $("dial-caption").textContent = `sun az ${fmtDeg(az)} · el ${fmtDeg(sun.elevation_deg)}${edited ? " (edited)" : ""}`;
  } else {
    delete arrow.dataset.azimuth;
    $("dial-caption").textContent = noSunP === undefined ? "no sun" : `no sun · p ${noSunP.toFixed(2)}`;
  }
}

function drawDome(pngB64, sun, candidates) {
  if (pngB64) $("dome-img").src = png(pngB64);
  const m = $("dome-sun");
  m.hidden = !sun;
  if (sun) placeDomeSun(sun.azimuth_deg, sun.elevation_deg);
  const c = $("dome-candidates");
  c.textContent = "";
  for (const k of candidates || []) {
    const s = document.createElement("span");
    s.style.left = `${((k.azimuth_deg + 180) / 360) * 100}%`;
    s.style.top = `${((90 - clamp(k.elevation_deg, 0, 90)) / 90) * 100}%`;
    s.title = `candidate az ${fmtDeg(k.azimuth_deg)} el ${fmtDeg(k.elevation_deg)} p ${k.probability.toFixed(3)}`;
    c.append(s);
  }
  $("dome-value").textContent = sun ? `Sun at azimuth ${fmtDeg(sun.azimuth_deg)}, elevation ${fmtDeg(sun.elevation_deg)}`
    : "No sun";
}

function placeDomeSun(az, el) {
  const m = $("dome-sun");
  m.hidden = false;
  let a = ((az + 180) % 360 + 360) % 360 - 180;
  if (a === -180) a = 180;
  m.style.left = `${((a + 180) / 360) * 100}%`;
  m.style.top = `${((90 - clamp(el, 0, 90)) / 90) * 100}%`;
}

function setSunInputs(sun) {
  $("az").value = String(round1(sun.azimuth_deg));
  $("el").value = String(round1(sun.elevation_deg));
}

async function drawVisibility(vis, fit) {
  const canvas = $("vis-overlay");
  if (!vis || !state.W) { canvas.hidden = true; return; }
  try {
    const im = await loadImg(new Image(), png(vis.png));
    canvas.width = vis.width; canvas.height = vis.height;
    const ctx = canvas.getContext("2d");
    ctx.drawImage(im, 0, 0);
    const d = ctx.getImageData(0, 0, vis.width, vis.height);
    const px = d.data;
    for (let i = 0; i < px.length; i += 4) {  // lit -> warm yellow, shadowed -> blue
      const v = px[i] / 255;
      px[i] = 47 + (242 - 47) * v; px[i + 1] = 93 + (193 - 93) * v; px[i + 2] = 171 + (78 - 171) * v; px[i + 3] = 255;
    }
    ctx.putImageData(d, 0, 0);
    // The network grid covers [offset, offset + net/scale] of the upload (resize: all of it; crop/pad: part/more).
    const w = fit.net_width / fit.scale_x, h = fit.net_height / fit.scale_y;
    canvas.style.left = `${(fit.offset_x / state.W) * 100}%`;
    canvas.style.top = `${(fit.offset_y / state.H) * 100}%`;
    canvas.style.width = `${(w / state.W) * 100}%`;
    canvas.style.height = `${(h / state.H) * 100}%`;
    canvas.hidden = !$("show-vis").checked;
  } catch {
    canvas.hidden = true;
  }
}

function drawPointCards(pixels, previews) {
  const box = $("point-cards");
  box.textContent = "";
  $("points-section").hidden = pixels.length === 0;
  pixels.forEach((p, i) => {
    const pv = previews ? previews[i] : p.previews;
    const card = document.createElement("figure");
    card.className = "point-card";
    card.dataset.index = String(i);
    const h = document.createElement("h4");
    const name = document.createElement("span");
    name.textContent = `Point ${i + 1} · (${p.x}, ${p.y})`;
    const v = document.createElement("span");
    v.className = `verdict ${p.visibility_class}`;
    v.textContent = p.visibility_class;
    v.title = "sun visibility from the 7×7 patch of the visibility map around the point";
    h.append(name, v);
    const row = document.createElement("div");
    row.className = "previews";
    if (pv) {
      const pano = new Image();
      pano.className = "pano"; pano.alt = `Tone-mapped lighting panorama at point ${i + 1}`;
      pano.src = png(pv.panorama_png);
      const sph = new Image();
      sph.className = "sphere"; sph.alt = `White diffuse sphere lit by the panorama of point ${i + 1}`;
      sph.src = png(pv.sphere_png);
      row.append(pano, sph);
    }
    const note = document.createElement("p");
    note.textContent = `sun visibility ${p.sun_visibility.toFixed(2)} · network grid (${p.x_net.toFixed(1)}, ` +
      `${p.y_net.toFixed(1)})${p.in_view === false ? " · outside the crop: lighting of the nearest border point" : ""}`;
    card.append(h, row, note);
    box.append(card);
  });
}

// ------------------------------------------------------------------ edits (/v1/render)
function requestRender(spec) {
  if (!state.codes) { showError(new Error("estimate a photo first: edits re-render its lighting codes")); return; }
  state.pendingRender = spec;
  if (!state.rendering) void renderLoop();
}

async function renderLoop() {
  state.rendering = true;
  try {
    while (state.pendingRender) {
      const spec = state.pendingRender;
      state.pendingRender = null;
      await runRender(spec);
    }
  } finally {
    state.rendering = false;
  }
}

async function runRender(spec) {
  clearError();
  const body = { ...state.codes, outputs: RENDER_OUTPUTS, ...spec };
  if ($("quality").value) body.quality = $("quality").value;
  status("Rendering the edited lighting…", true);
  const t0 = performance.now();
  try {
    const r = await api("v1/render", { method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body) });
    const rtt = performance.now() - t0;
    const sun = r.sun && r.sun.above_horizon ? { azimuth_deg: r.sun.azimuth_deg, elevation_deg: r.sun.elevation_deg }
      : null;
    state.current = { sun, edited: true, render: r, rtt };
    if (r.sun) setSunInputs(r.sun);
    drawDial(sun, true);
    drawDome(r.sky_dome_png, sun, []);
    const where = r.sun ? `sun at az ${fmtDeg(r.sun.azimuth_deg)}, el ${fmtDeg(r.sun.elevation_deg)}` +
      `${r.sun.above_horizon ? "" : " (below the horizon: no sun)"}${r.sun.source === "datetime" ? " from date and place" : ""}`
      : "no sun";
    $("dome-state").textContent = `edited: ${where}${state.skySource ? `, ${state.skySource}` : ""}`;
    $("reset").disabled = false;
    const px = state.est.pixels || [];
    drawPointCards(px, r.previews || []);
    drawDownloads();
    drawTimings();
    status(`Rendered ${where} in ${fmtMs(rtt)} ms.`);
  } catch (e) {
    status("");
    showError(e, "Render");
  }
}

function sunFromInputs() {
  const az = Number($("az").value), el = Number($("el").value);
  if ($("az").value.trim() === "" || !Number.isFinite(az)) throw new Error("azimuth: enter a number of degrees");
  if ($("el").value.trim() === "" || !Number.isFinite(el)) throw new Error("elevation: enter a number of degrees");
  return { azimuth_deg: az, elevation_deg: el };
}

function domeAngles(e) {
  const r = $("dome-img").getBoundingClientRect();
  const u = clamp((e.clientX - r.left) / r.width, 0, 1), v = clamp((e.clientY - r.top) / r.height, 0, 1);
  return { azimuth_deg: round1(u * 360 - 180), elevation_deg: round1(90 - v * 90) };
}

async function swapSky(file) {
  if (!file) return;
  if (!state.codes) { showError(new Error("estimate the first photo before swapping in another sky")); return; }
  clearError();
  const fd = new FormData();
  fd.append("image", file, file.name || "photo");
  fd.append("pixels", "[]");
  fd.append("outputs", "global");
  if ($("quality").value) fd.append("quality", $("quality").value);
  status(`Estimating the sky of ${file.name}…`, true);
  try {
    const other = await api("v1/estimate", { method: "POST", body: fd });
    state.codes = { ...state.codes, sky_code: other.global.sky_code };
    let sun = state.current?.sun ?? null;
    if ($("take-sun").checked) {
      state.codes.sun_code = other.global.sun_code;
      state.codes.sun_irradiance = other.global.sun_irradiance ?? null;
      sun = other.global.sun ? { azimuth_deg: other.global.sun.azimuth_deg,
        elevation_deg: other.global.sun.elevation_deg } : null;
    }
    state.skySource = `sky${$("take-sun").checked ? " and sun" : ""} of ${file.name}`;
    $("sky-source").textContent = state.skySource;
    requestRender({ sun });
  } catch (e) {
    status("");
    showError(e, `Sky of ${file.name}`);
  }
}

// ------------------------------------------------------------------ downloads and timings
function b64bytes(b64) {
  const s = atob(b64);
  const a = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
  return a;
}

function download(name, data, type) {
  const url = URL.createObjectURL(new Blob([data], { type }));
  const a = document.createElement("a");
  a.href = url; a.download = name;
  document.body.append(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 5000);
}

function drawDownloads() {
  const box = $("downloads");
  box.textContent = "";
  const est = state.est, r = state.current?.render;
  const px = est.pixels || [];
  const items = [];
  const tag = r ? "_edit" : "";
  const dome = r ? r.sky_dome_exr : est.global.sky_dome_exr;
  if (dome) items.push([`sky_dome${tag}.exr`, () => download(`sky_dome${tag}.exr`, b64bytes(dome), "image/x-exr")]);
  px.forEach((p, i) => {
    const e = r ? r.panoramas_exr?.[i] : p.panorama_exr;
    const name = `local_${numName(p.x)}_${numName(p.y)}${tag}.exr`;
    if (e) items.push([name, () => download(name, b64bytes(e), "image/x-exr")]);
  });
  const shs = r ? r.sh : px.map((p) => p.sh);
  if (shs && shs.length && shs.every(Boolean)) {
    const name = `sh${tag}.json`;
    items.push([name, () => download(name, JSON.stringify({
      frame: FRAME,
      basis: "order 2, 9x3: row k = l(l+1)+m, column RGB; L_k = ∫ L Y_k dω (orthonormal real basis, no " +
        "Condon–Shortley phase); 'threejs': 27 floats for THREE.SphericalHarmonics3.fromArray",
      source: r ? "render" : "estimate",
      pixels: px.map((p, i) => ({ x: p.x, y: p.y, coefficients: shs[i].coefficients, threejs: shs[i].threejs })),
    }, null, 2), "application/json")]);
  }
  items.push(["estimate.json", () => {
    const strip = (k, v) => (typeof v === "string" && v.length > 200 && /(_exr|_png|png)$/.test(k) ? undefined : v);
    download("estimate.json", JSON.stringify(est, strip, 2), "application/json");
  }]);
  for (const [label, fn] of items) {
    const b = document.createElement("button");
    b.type = "button"; b.textContent = `⤓ ${label}`; b.dataset.file = label;
    b.setAttribute("aria-label", `Download ${label}`);
    b.addEventListener("click", fn);
    box.append(b);
  }
}

function stages(t) {
  return Object.entries(t).filter(([k]) => k !== "total").map(([k, v]) => `${k} ${fmtMs(v)}`).join(" · ");
}

function drawTimings() {
  const dl = $("timings");
  dl.textContent = "";
  const add = (k, v) => {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v;
    dl.append(dt, dd);
  };
  const est = state.est;
  add("estimate", `${fmtMs(est.timing_ms.total)} ms on the server, ${fmtMs(state.estRtt)} ms round trip` +
    ` (feature cache ${est.image.feature_cache})`);
  add("stages (ms)", stages(est.timing_ms));
  const r = state.current?.render;
  if (r) {
    add("render", `${fmtMs(r.timing_ms.total)} ms on the server, ${fmtMs(state.current.rtt)} ms round trip`);
    add("stages (ms)", stages(r.timing_ms));
  }
  add("model", `${est.model.name} (${est.model.preset}, quality ${est.model.quality})`);
}

// ------------------------------------------------------------------ wiring
function wire() {
  $("photo").addEventListener("change", (e) => { void setPhoto(e.target.files[0]); });
  $("controls").addEventListener("submit", (e) => { e.preventDefault(); void runEstimate(); });
  $("error-close").addEventListener("click", clearError);
  $("suggest").addEventListener("click", suggestPoints);
  $("clear-points").addEventListener("click", () => { state.points = []; state.suggested = false; drawPoints(); markStale(); });
  $("show-vis").addEventListener("change", () => {
    $("vis-overlay").hidden = !$("show-vis").checked || !state.est?.visibility;
  });

  const drop = $("drop");
  document.addEventListener("dragover", (e) => e.preventDefault());
  document.addEventListener("drop", (e) => e.preventDefault());
  drop.addEventListener("dragenter", () => drop.classList.add("over"));
  drop.addEventListener("dragleave", (e) => { if (!drop.contains(e.relatedTarget)) drop.classList.remove("over"); });
  drop.addEventListener("drop", (e) => {
    e.preventDefault(); drop.classList.remove("over");
    const f = e.dataTransfer?.files?.[0];
    if (f) void setPhoto(f);
  });

  const stage = $("stage");
  stage.addEventListener("click", (e) => {
    if (e.target.closest(".pt")) return;
    const r = $("photo-img").getBoundingClientRect();
    addPointAt(clamp((e.clientX - r.left) / r.width, 0, 1), clamp((e.clientY - r.top) / r.height, 0, 1));
  });
  stage.addEventListener("focus", () => { $("crosshair").hidden = false; drawCrosshair(); });
  stage.addEventListener("blur", () => { $("crosshair").hidden = true; });
  stage.addEventListener("keydown", (e) => {
    if (e.target !== stage) return;
    const step = e.shiftKey ? 0.005 : 0.025;
    const c = state.cursor;
    const moves = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step], ArrowDown: [0, step] };
    if (moves[e.key]) {
      c.u = clamp(c.u + moves[e.key][0], 0, 0.9999); c.v = clamp(c.v + moves[e.key][1], 0, 0.9999);
      drawCrosshair();
    } else if (e.key === "Enter" || e.key === " ") {
      addPointAt(c.u, c.v);
    } else if (e.key === "Delete" || e.key === "Backspace") {
      if (state.points.length) removePoint(state.points.length - 1);
    } else {
      return;
    }
    e.preventDefault();
  });

  $("sun-form").addEventListener("submit", (e) => {
    e.preventDefault();
    try { requestRender({ sun: sunFromInputs() }); } catch (err) { showError(err, "Sun position"); }
  });
  $("no-sun").addEventListener("click", () => requestRender({ sun: null }));
  $("reset").addEventListener("click", () => { if (state.est) { showEstimate(); status("Back to the estimate."); } });
  $("date-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const when = $("when").value, tz = $("tz").value.trim();
    if (!when) { showError(new Error("local time: choose a date and time"), "Sun from date"); return; }
    if (!/^(Z|[+-]\d{2}:\d{2})$/.test(tz)) {
      showError(new Error(`UTC offset "${tz}": write it as +02:00, -05:00 or Z`), "Sun from date");
      return;
    }
    requestRender({
      datetime: `${when.length === 16 ? `${when}:00` : when}${tz}`,
      latitude: Number($("lat").value), longitude: Number($("lon").value), heading_deg: Number($("heading").value),
    });
  });
  $("sky-photo").addEventListener("change", (e) => { void swapSky(e.target.files[0]); e.target.value = ""; });

  const dome = $("dome");
  dome.addEventListener("pointerdown", (e) => {
    if (!state.codes) return;
    dome.setPointerCapture(e.pointerId);
    state.dragging = true;
    state.domeSun = domeAngles(e);
    placeDomeSun(state.domeSun.azimuth_deg, state.domeSun.elevation_deg);
    setSunInputs(state.domeSun);
  });
  dome.addEventListener("pointermove", (e) => {
    if (!state.dragging) return;
    state.domeSun = domeAngles(e);
    placeDomeSun(state.domeSun.azimuth_deg, state.domeSun.elevation_deg);
    setSunInputs(state.domeSun);
  });
  const release = () => {
    if (!state.dragging) return;
    state.dragging = false;
    requestRender({ sun: state.domeSun });
  };
  dome.addEventListener("pointerup", release);
  dome.addEventListener("pointercancel", () => { state.dragging = false; });
  dome.addEventListener("keydown", (e) => {
    if (!state.codes) return;
    let s;
    try { s = sunFromInputs(); } catch { s = { azimuth_deg: 0, elevation_deg: 30 }; }
    const step = e.shiftKey ? 1 : 5;
    const moves = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, step], ArrowDown: [0, -step] };
    if (moves[e.key]) {
      let az = s.azimuth_deg + moves[e.key][0];
      az = ((az + 180) % 360 + 360) % 360 - 180;
      if (az === -180) az = 180;
      s = { azimuth_deg: round1(az), elevation_deg: clamp(round1(s.elevation_deg + moves[e.key][1]), 0, 90) };
      setSunInputs(s); placeDomeSun(s.azimuth_deg, s.elevation_deg);
      $("dome-value").textContent = `Sun at azimuth ${fmtDeg(s.azimuth_deg)}, elevation ${fmtDeg(s.elevation_deg)}`;
      clearTimeout(state.keyTimer);
      state.keyTimer = setTimeout(() => requestRender({ sun: s }), 450);
    } else if (e.key === "Enter") {
      clearTimeout(state.keyTimer);
      requestRender({ sun: s });
    } else {
      return;
    }
    e.preventDefault();
  });
}

wire();
void loadModel();
