// sitelens live view: the drawing, the current frame warped onto it, the footprint trail,
// annotations and follow-ups as they happen. Plain JavaScript, no build step, no libraries.
//
// Frames of reference: drawing metres (x right, y up, origin bottom-left); drawing pixels
// (u right, v down) = the SVG overlay's user units; frame pixels (u right, v down).
// H_drawing_from_frame (3x3, from the server) maps frame pixels to drawing metres.
"use strict";

const SITE = document.body.dataset.site;
const SITE_URL = encodeURIComponent(SITE);   // a site name with spaces, say, in every URL
const TOKEN = new URLSearchParams(location.search).get("token");
const TRAIL_MAX = 40;
const SVGNS = "http://www.w3.org/2000/svg";

const state = {
  info: null,            // {px_per_m, width_px, height_px}
  trail: [],             // recent footprints: {corners_px: [[u, v] x4], method}
  current: null,         // the latest registration event
  frameShown: null,      // {flight_id, index, width, height} of the frame in the side panel
  annotations: new Map(),
  followups: new Map(),
  eventTimes: [],
  registrations: 0,
  loading: null,         // frame image being loaded, and the one waiting after it
  pendingFrame: null,
  warpedShown: null,     // {H, width, height} of the frame drawn warped on the drawing (none: hidden)
  readOnly: false,       // a viewer token: no annotating, no follow-ups
  retryMs: 1000,         // the next reconnection's wait (doubles while the server is away)
};

const $ = (id) => document.getElementById(id);

function withToken(url) {
  if (!TOKEN) return url;
  return url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(TOKEN);
}

async function api(path, opts = {}) {
  const headers = Object.assign({}, opts.headers || {});
  if (TOKEN) headers["Authorization"] = "Bearer " + TOKEN;
  if (opts.body && !headers["Content-Type"]) headers["Content-Type"] = "application/json";
  const r = await fetch(path, Object.assign({}, opts, { headers, credentials: "same-origin" }));
  if (!r.ok) {
    let detail = r.statusText;
    try { const j = await r.json(); detail = typeof j.detail === "string" ? j.detail : JSON.stringify(j.detail); } catch (e) {}
    throw new Error(`${r.status}: ${detail}`);
  }
  return r.json();
}

function say(text, isError = false) {
  const m = $("message");
  m.textContent = text;
  m.className = "small" + (isError ? " error" : "");
}

// -- geometry -----------------------------------------------------------------------------
function mToPx(p) {  // drawing metres -> drawing pixels
  const i = state.info;
  return [p[0] * i.px_per_m, i.height_px - p[1] * i.px_per_m];
}
function pxToM(p) {  // drawing pixels -> drawing metres
  const i = state.info;
  return [p[0] / i.px_per_m, (i.height_px - p[1]) / i.px_per_m];
}
function matMul(A, B) {
  const C = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++)
    for (let k = 0; k < 3; k++) C[r][c] += A[r][k] * B[k][c];
  return C;
}
function displayScale() {
  const img = $("drawing");
  return img.clientWidth > 0 && state.info ? img.clientWidth / state.info.width_px : 1;
}
// CSS matrix3d placing a frame image (its own pixels) onto the displayed drawing.
function frameTransform(H, w, h) {
  const i = state.info, s = displayScale();
  const A = [[s * i.px_per_m, 0, 0], [0, -s * i.px_per_m, s * i.height_px], [0, 0, 1]];
  let M = matMul(A, H);
  const wc = M[2][0] * w / 2 + M[2][1] * h / 2 + M[2][2];  // keep the frame centre at w > 0
  const k = 1 / wc;
  M = M.map((row) => row.map((v) => v * k));
  const v = [M[0][0], M[1][0], 0, M[2][0], M[0][1], M[1][1], 0, M[2][1], 0, 0, 1, 0, M[0][2], M[1][2], 0, M[2][2]];
  if (!v.every(Number.isFinite)) return null;
  return "matrix3d(" + v.map((x) => +x.toPrecision(12)).join(",") + ")";
}

// -- drawing the overlay ------------------------------------------------------------------
function el(tag, attrs, parent) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
function pts(corners) { return corners.map((p) => p[0].toFixed(1) + "," + p[1].toFixed(1)).join(" "); }

function renderTrail() {
  const g = $("trail");
  g.replaceChildren();
  const n = state.trail.length;
  state.trail.forEach((f, k) => {
    el("polygon", { points: pts(f.corners_px), class: "footprint trail " + f.method,
                    "stroke-opacity": (0.15 + 0.6 * (k + 1) / n).toFixed(3) }, g);
  });
  const c = $("current");
  c.replaceChildren();
  if (n && state.current && state.current.registration.ok) {
    const f = state.trail[n - 1];
    el("polygon", { points: pts(f.corners_px), class: "current " + f.method }, c);
  }
}

function renderAnnotations() {
  const g = $("annotations");
  g.replaceChildren();
  const list = $("ann-list");
  list.replaceChildren();
  const r = Math.max(4, state.info.width_px / 130);
  for (const a of [...state.annotations.values()].sort((p, q) => p.id - q.id)) {
    const [u, v] = mToPx([a.x_m, a.y_m]);
    const grp = el("g", { class: "annotation", "data-id": a.id }, g);
    el("circle", { cx: u, cy: v, r: r }, grp);
    const t = el("text", { x: u + 1.4 * r, y: v - 1.2 * r, "font-size": 3.2 * r }, grp);
    t.textContent = a.label;
    const li = document.createElement("li");
    li.dataset.id = a.id;
    li.innerHTML = "<b></b> <span class=where></span><div class=small></div>";
    li.querySelector("b").textContent = a.label;
    li.querySelector(".where").textContent =
      `(${a.x_m.toFixed(2)} m, ${a.y_m.toFixed(2)} m)` + (a.frame ? ` · ${a.frame}` : "");
    li.querySelector("div").textContent = [a.note, a.author].filter(Boolean).join(" — ");
    list.appendChild(li);
  }
  $("ann-count").textContent = state.annotations.size;
  document.body.dataset.annotations = String(state.annotations.size);
}

function renderFollowups() {
  const g = $("followups");
  g.replaceChildren();
  const list = $("fu-list");
  list.replaceChildren();
  for (const f of [...state.followups.values()].sort((p, q) => p.id - q.id)) {
    const [x0, y0, x1, y1] = f.region_drawing_m;
    const a = mToPx([x0, y1]), b = mToPx([x1, y0]);
    el("rect", { x: a[0], y: a[1], width: b[0] - a[0], height: b[1] - a[1],
                 class: "followup " + f.status, "data-id": f.id }, g);
    const li = document.createElement("li");
    li.dataset.id = f.id;
    let text = `${f.status}: [${f.region_drawing_m.map((v) => v.toFixed(2)).join(", ")}] m at ${f.gsd_cm_per_px} cm/px`;
    if (f.status === "closed" && f.closed_by_frame) text += ` · by ${f.closed_by_frame}`;
    const plan = f.plan;
    if (plan && plan.distance_m != null) text += ` · stand off ${plan.distance_m.toFixed(1)} m`;
    if (plan && plan.target) text += ` at ${plan.target.lat.toFixed(6)}, ${plan.target.lon.toFixed(6)}, yaw ${plan.gimbal_yaw_deg.toFixed(0)}°`;
    li.textContent = text;
    list.appendChild(li);
  }
}

// -- the current frame ----------------------------------------------------------------------
function showFrame(ev) {
  // Load the frame image once, then show it warped onto the drawing and in the side panel.
  if (state.loading) { state.pendingFrame = ev; return; }
  const img = new Image();
  state.loading = img;
  img.onload = () => {
    state.loading = null;
    const reg = ev.registration;
    const warped = $("warped"), frame = $("frame");
    frame.src = img.src;
    state.frameShown = { flight_id: ev.flight_id, index: ev.index, width: reg.width, height: reg.height,
                         name: reg.frame, ok: reg.ok };
    $("frame-info").textContent = `flight ${ev.flight_id} · frame ${ev.index} · ${reg.frame}` +
      (reg.ok ? "" : ` · not registered (${reg.reason || reg.status})`);
    const tf = reg.ok && reg.H_drawing_from_frame ? frameTransform(reg.H_drawing_from_frame, reg.width, reg.height) : null;
    if (tf) {
      warped.src = img.src;
      warped.style.width = reg.width + "px";
      warped.style.height = reg.height + "px";
      warped.style.transform = tf;
      warped.style.visibility = "visible";
      warped.dataset.index = ev.index;
      state.warpedShown = { H: reg.H_drawing_from_frame, width: reg.width, height: reg.height };
    } else {  // not registered: no earlier frame's picture left on the drawing as if it were this one
      warped.style.visibility = "hidden";
      delete warped.dataset.index;
      state.warpedShown = null;
    }
    if (state.pendingFrame) { const next = state.pendingFrame; state.pendingFrame = null; showFrame(next); }
  };
  img.onerror = () => {  // gone from the server's recent-frame buffer: skip it
    state.loading = null;
    if (state.pendingFrame) { const next = state.pendingFrame; state.pendingFrame = null; showFrame(next); }
  };
  img.src = withToken(ev.frame_url);
}

/** Every second: once no registration came for 3 s the frame rate and latency are stale ("–"),
 *  and the status says how long ago the last one came. */
function ageFigures() {
  const now = performance.now();
  while (state.eventTimes.length && now - state.eventTimes[0] > 3000) state.eventTimes.shift();
  if (state.lastEventAt && now - state.lastEventAt > 3000) {   // the status keeps what the last frame said
    $("rate").textContent = "–";
    $("latency").textContent = "–";
    $("status").title = `last frame ${Math.round((now - state.lastEventAt) / 1000)} s ago`;
    $("status").style.opacity = "0.6";
  }
}
setInterval(ageFigures, 1000);

function onRegistration(ev, replay = false) {
  // replay: the site's latest registration, shown on opening the page; not a frame of this session
  const reg = ev.registration;
  if (!replay) {
    state.registrations += 1;
    state.eventTimes.push(performance.now());
    state.lastEventAt = performance.now();
  } else {
    state.lastEventAt = null;                 // a frame of an earlier session: nothing to age
  }
  $("status").style.opacity = "";
  $("status").title = "";
  document.body.dataset.registrations = String(state.registrations);
  $("nregs").textContent = state.registrations;
  const now = performance.now();
  while (state.eventTimes.length && now - state.eventTimes[0] > 3000) state.eventTimes.shift();
  const span = (now - state.eventTimes[0]) / 1000;
  $("rate").textContent = state.eventTimes.length > 1 && span > 0 ? ((state.eventTimes.length - 1) / span).toFixed(1) : "–";
  $("latency").textContent = ev.latency_ms != null ? ev.latency_ms.toFixed(0) : "–";
  $("errcm").textContent = reg.error_estimate_cm != null ? reg.error_estimate_cm.toFixed(1) : "–";
  if (ev.stream) {  // frames of this flight the drone side never sent (flow control) or the server dropped
    $("ndropped").textContent = ev.stream.skipped_by_client + ev.stream.dropped_by_server;
    $("ndropped").title = `${ev.stream.skipped_by_client} skipped by the sender (stale, no token) + ` +
      `${ev.stream.dropped_by_server} dropped by the server; ${ev.stream.received} received` +
      (ev.stream.refused ? `, ${ev.stream.refused} of them refused (bad header or image)` : "");
  }
  const st = $("status");
  if (reg.ok) {
    st.className = "pill ok";
    st.textContent = `registered · ${reg.method}` + (reg.inliers ? ` · ${reg.inliers} inliers` : "");
  } else {
    st.className = "pill bad";
    st.textContent = `${reg.status}: ${reg.reason || ""}`.slice(0, 90);
  }
  state.current = ev;
  if (reg.ok && reg.corners_drawing_m) {
    state.trail.push({ corners_px: reg.corners_drawing_m.map(mToPx), method: reg.method });
    while (state.trail.length > TRAIL_MAX) state.trail.shift();
  }
  renderTrail();
  if (ev.frame_url) showFrame(ev);
}

// -- annotating -------------------------------------------------------------------------------
function readOnly(on) {
  // a viewer token may look, not annotate nor send the drone: the form is off, and says why
  state.readOnly = on;
  for (const el of $("ann-form").querySelectorAll("input")) el.disabled = on;
  $("ann-form").classList.toggle("readonly", on);
  $("ro-note").hidden = !on;
}
function formFields() {
  return { label: $("label").value.trim() || "defect", note: $("note").value, author: $("author").value };
}
function mode() { return document.querySelector("input[name=mode]:checked").value; }

async function postAnnotation(body) {
  try {
    const a = await api(`/api/sites/${SITE_URL}/annotations`, { method: "POST", body: JSON.stringify(body) });
    state.annotations.set(a.id, a);
    renderAnnotations();
    say(`annotation ${a.id} saved at (${a.x_m.toFixed(2)} m, ${a.y_m.toFixed(2)} m)`);
  } catch (e) { say("annotation not saved: " + e.message, true); }
}

function overlayPoint(e) {
  const r = $("overlay").getBoundingClientRect();
  return [(e.clientX - r.left) / r.width * state.info.width_px, (e.clientY - r.top) / r.height * state.info.height_px];
}

let dragStart = null;
function setupInput() {
  const ov = $("overlay"), drag = $("drag");
  ov.addEventListener("mousedown", (e) => {
    if (!state.info || state.readOnly || mode() !== "followup") return;
    dragStart = overlayPoint(e);
    drag.setAttribute("visibility", "visible");
    e.preventDefault();
  });
  ov.addEventListener("mousemove", (e) => {
    if (!dragStart) return;
    const p = overlayPoint(e);
    drag.setAttribute("x", Math.min(p[0], dragStart[0])); drag.setAttribute("y", Math.min(p[1], dragStart[1]));
    drag.setAttribute("width", Math.abs(p[0] - dragStart[0])); drag.setAttribute("height", Math.abs(p[1] - dragStart[1]));
  });
  window.addEventListener("mouseup", async (e) => {  // released anywhere: a drag never stays stuck
    if (!dragStart) return;
    const a = pxToM(dragStart), b = pxToM(overlayPoint(e));
    dragStart = null;
    drag.setAttribute("visibility", "hidden");
    const region = [Math.min(a[0], b[0]), Math.min(a[1], b[1]), Math.max(a[0], b[0]), Math.max(a[1], b[1])];
    if (region[2] - region[0] < 0.05 || region[3] - region[1] < 0.05) { say("drag a larger region", true); return; }
    try {
      const f = await api(`/api/sites/${SITE_URL}/followups`, { method: "POST", body: JSON.stringify({
        region_drawing_m: region, gsd_cm_per_px: parseFloat($("gsd").value) || 0.5, note: $("note").value }) });
      state.followups.set(f.id, f);
      renderFollowups();
      say(`follow-up ${f.id} sent to the drone`);
    } catch (err) { say("follow-up not sent: " + err.message, true); }
  });
  ov.addEventListener("click", (e) => {
    if (!state.info || state.readOnly || mode() !== "point") return;
    const m = pxToM(overlayPoint(e));
    postAnnotation(Object.assign(formFields(), { drawing_m: m }));
  });
  $("frame").addEventListener("click", (e) => {
    const f = state.frameShown;
    if (!f || state.readOnly || mode() !== "point") return;
    const r = e.currentTarget.getBoundingClientRect();
    const px = [(e.clientX - r.left) / r.width * f.width, (e.clientY - r.top) / r.height * f.height];
    postAnnotation(Object.assign(formFields(), { flight_id: f.flight_id, frame_index: f.index, px }));
  });
  window.addEventListener("resize", () => {  // the frame shown warped, which need not be the latest
    const w = state.warpedShown;
    if (w) {
      const tf = frameTransform(w.H, w.width, w.height);
      if (tf) $("warped").style.transform = tf;
    }
  });
}

// -- the live socket ---------------------------------------------------------------------------
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(withToken(`${proto}://${location.host}/api/sites/${SITE_URL}/live`));
  const conn = $("conn");
  let opened = false;
  ws.onopen = () => { opened = true; state.retryMs = 1000; conn.className = "pill live"; conn.textContent = "live"; };
  ws.onmessage = (m) => {
    let ev;
    try { ev = JSON.parse(m.data); } catch (e) { return; }
    if (ev.type === "hello") {
      state.info = state.info || { px_per_m: ev.px_per_m, width_px: ev.width_px, height_px: ev.height_px };
      readOnly(ev.role === "viewer");
    } else if (ev.type === "registration") {
      if (state.info) onRegistration(ev);
    } else if (ev.type === "annotation") {
      state.annotations.set(ev.annotation.id, ev.annotation);
      if (state.info) renderAnnotations();
    } else if (ev.type === "followup") {
      const old = state.followups.get(ev.followup.id);
      state.followups.set(ev.followup.id, Object.assign({}, old || {}, ev.followup, { plan: ev.followup.plan || (old && old.plan) }));
      if (state.info) renderFollowups();
    }
  };
  ws.onclose = async (e) => {
    conn.className = "pill bad";
    if (e.code === 1008 || e.code === 4401 || e.code === 4403) {
      conn.textContent = "refused: " + (e.reason || e.code);
      return;
    }
    if (!opened) {  // refused at the handshake (an HTTP answer, seen here as 1006): ask why, once
      try { await api(`/api/sites/${SITE_URL}`); } catch (err) {
        if (/^40[134]:/.test(err.message)) {
          conn.textContent = "refused: " + err.message.slice(0, 80);
          conn.title = err.message;
          say("the live feed was refused: " + err.message + " (a new token is needed; reload the page with it)", true);
          return;
        }
      }
    }
    conn.textContent = "reconnecting…";
    const wait = state.retryMs || 1000;
    state.retryMs = Math.min(2 * wait, 15000);  // 1, 2, 4 … 15 s while the server is away
    setTimeout(() => { loadLists().catch(() => {}); connect(); }, wait);
  };
}

async function loadLists() {
  const [anns, fus] = await Promise.all([api(`/api/sites/${SITE_URL}/annotations`), api(`/api/sites/${SITE_URL}/followups`)]);
  for (const a of anns) state.annotations.set(a.id, a);
  for (const f of fus) state.followups.set(f.id, f);
  renderAnnotations();
  renderFollowups();
}

async function main() {
  for (const [id, path] of [["exp-bcf21", "annotations.bcfzip?version=2.1"], ["exp-bcf30", "annotations.bcfzip?version=3.0"],
                            ["exp-geojson", "annotations.geojson"], ["exp-csv", "annotations.csv"]]) {
    $(id).href = withToken(`/api/sites/${SITE_URL}/${path}`);
  }
  setupInput();
  try {
    const info = await api(`/api/sites/${SITE_URL}`);
    state.info = { px_per_m: info.px_per_m, width_px: info.width_px, height_px: info.height_px };
    $("overlay").setAttribute("viewBox", `0 0 ${info.width_px} ${info.height_px}`);
    const img = $("drawing");
    await new Promise((ok, fail) => { img.onload = ok; img.onerror = () => fail(new Error("drawing not readable")); img.src = withToken(info.drawing_url); });
    await loadLists();
    const last = await api(`/api/sites/${SITE_URL}/live/latest`);
    if (last.latest) {
      const l = last.latest;
      onRegistration({ type: "registration", flight_id: l.flight_id, index: l.index, registration: l.registration,
                       latency_ms: null, frame_url: `/api/sites/${SITE_URL}/flights/${l.flight_id}/frames/${l.index}.jpg` }, true);
    }
    document.body.dataset.ready = "1";
  } catch (e) {
    say("cannot load the site: " + e.message, true);
    $("conn").className = "pill bad";
    $("conn").textContent = "error";
    return;
  }
  connect();
}

main();
