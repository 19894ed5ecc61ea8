// sitelens model viewer: the points of a model folder and one frustum per registered photo.
//
// Data (same server, see sitelens/server/model_viewer.py): /model/points.ply (binary PLY, metres),
// /model/cameras.json, /model/report.json, /model/thumbs/*. World frame: ENU metres (x east,
// y north, z up) when cameras.json says "enu", else the SfM frame, whose "up" is taken as the
// mean of the cameras' up directions. Camera axes are COLMAP's: x right, y down, z forward;
// centre_m is the projection centre, R_world_from_cam its rotation (rows), K in pixels.
// Tests drive window.sitelensViewer = {ready, points, frustums, selected, error, animating, select(name),
// screenOf(name) → CSS px of that image plane's centre, up() → the scene's up [x, y, z],
// days: [{day, photos, colour}], showDay(day, on)}.
// ?select=NAME opens looking through NAME. Photos of several capture days get one colour a day.
// When MODEL/progress/ holds `sitelens progress` output, the as-planned IFC model is drawn too
// (/model/progress/plan.ply, coloured by state; /model/progress/progress.json for the legend):
// viewer.plan = {elements, states, shown, selected}, viewer.showPlan(on); a click on the plan shows
// that element (viewer.screenOfElement(guid) → CSS px of its centre, for tests).
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { PLYLoader } from 'three/addons/loaders/PLYLoader.js';

const viewer = { ready: false, error: null, statsShown: false, points: 0, frustums: 0, selected: null, animating: false, days: [], loaded: {},
                 select: (name) => select(name, true), screenOf: (name) => screenOf(name),
                 up: () => state.up.toArray(),
                 showDay: (day, on) => showDay(day, on), plan: null, showPlan: (on) => showPlan(on),
                 screenOfElement: (guid) => screenOfElement(guid) };
window.sitelensViewer = viewer;

const $ = (id) => document.getElementById(id);
const COLOR = { wire: 0xff6a3d, selected: 0x2ec4ff };
// one wire colour per capture day (the first day keeps the single-day orange)
const DAY_COLOURS = [0xff6a3d, 0xffd23f, 0x3bceac, 0x9b5de5, 0xf15bb5, 0x8ac926, 0xff924c, 0x4d96ff];
const dayOf = (e) => (e.capture_time ? String(e.capture_time).slice(0, 10) : 'no date');
const state = { cams: null, report: null, entries: [], byName: new Map(), up: new THREE.Vector3(0, 0, 1),
                box: null, centre: new THREE.Vector3(), radius: 1, baseDepth: 1, depth: 1, frame: 'sfm' };
let renderer, scene, camera, controls, points, pickables = [];

// ---------- loading ----------

async function getJSON(url, optional = false) {
  const r = await fetch(url);
  if (!r.ok) {
    if (optional && r.status === 404) return null;
    let detail = '';
    try { detail = (await r.json()).detail || ''; } catch (e) { /* not JSON */ }
    throw new Error(`${url}: HTTP ${r.status}${detail ? ' (' + detail + ')' : ''}`);
  }
  return r.json();
}

/** Bytes of a download so far, shown in the stats line while the model loads (a dense cloud
 * can be hundreds of MB) and kept in viewer.loaded[url] = { bytes, total } (total 0: unknown). */
function showLoading(url, ev) {
  const total = ev.lengthComputable ? ev.total : 0;
  viewer.loaded[url] = { bytes: ev.loaded, total };
  if (viewer.ready || viewer.error || viewer.statsShown) return;   // the plan loads after the figures are up
  const mb = (n) => (n / 1048576).toFixed(n < 10485760 ? 1 : 0);
  const name = url.split('/').pop();
  $('stats').textContent = total ? `loading ${name}… ${mb(ev.loaded)} of ${mb(total)} MB (${Math.floor(100 * ev.loaded / total)} %)`
                                 : `loading ${name}… ${mb(ev.loaded)} MB`;
}

/** The PLY's geometry; double properties (Open3D writes x, y, z as double) become float32: WebGL has no float64. */
async function loadPLY(url) {
  let geometry;
  try {
    geometry = await new PLYLoader().loadAsync(url, (ev) => showLoading(url, ev));
  } catch (e) {
    throw new Error(`${url}: ${e.message || e}`);
  }
  for (const [name, attr] of Object.entries(geometry.attributes)) {
    if (attr.array instanceof Float64Array) {
      geometry.setAttribute(name, new THREE.Float32BufferAttribute(attr.array, attr.itemSize, attr.normalized));
    }
  }
  return geometry;
}

function loadTexture(url) {
  return new THREE.TextureLoader().loadAsync(url).then((t) => { t.colorSpace = THREE.SRGBColorSpace; return t; });
}

// ---------- geometry of the scene ----------

// the top of a photo as shown, in its camera frame (x right, y down of the stored pixels), by
// EXIF Orientation: a portrait photo stored sideways (6, 8) has it along ∓x (sitelens.io.exif)
const SHOWN_UP = { 1: [0, -1, 0], 2: [0, -1, 0], 3: [0, 1, 0], 4: [0, 1, 0],
                   5: [-1, 0, 0], 6: [-1, 0, 0], 7: [1, 0, 0], 8: [1, 0, 0] };

/** Scene "up": ENU z, else the normalised mean of the cameras' up axes (the top of each photo as
 *  shown: −y of a camera, −x of one stored turned, …, in world). */
function sceneUp(cams) {
  if (cams.frame === 'enu') return new THREE.Vector3(0, 0, 1);
  const up = new THREE.Vector3();
  for (const e of cams.images) {
    const v = SHOWN_UP[e.exif_orientation] || SHOWN_UP[1], R = e.R_world_from_cam;
    up.add(new THREE.Vector3(R[0][0] * v[0] + R[0][1] * v[1], R[1][0] * v[0] + R[1][1] * v[1], R[2][0] * v[0] + R[2][1] * v[1]));
  }
  return up.lengthSq() > 1e-12 ? up.normalize() : new THREE.Vector3(0, -1, 0);
}

function quantile(sorted, q) { return sorted[Math.min(sorted.length - 1, Math.max(0, Math.round(q * (sorted.length - 1))))]; }

/** The 5–95 % box of the points (per axis, padded by 10 %), grown to hold every camera centre; metres (or SfM units). */
function sceneBounds(pos, centres) {
  const box = new THREE.Box3();
  const n = pos ? pos.count : 0;
  if (n > 0) {
    const stride = Math.max(1, Math.ceil(n / 20000));
    const lo = [], hi = [];
    for (let a = 0; a < 3; a++) {
      const v = [];
      for (let i = 0; i < n; i += stride) v.push(pos.getComponent(i, a));
      v.sort((x, y) => x - y);
      const q0 = quantile(v, 0.05), q1 = quantile(v, 0.95), pad = 0.1 * (q1 - q0);
      lo.push(q0 - pad); hi.push(q1 + pad);
    }
    box.set(new THREE.Vector3(...lo), new THREE.Vector3(...hi));
  }
  for (const c of centres) box.expandByPoint(c);
  if (box.isEmpty()) box.set(new THREE.Vector3(-1, -1, -1), new THREE.Vector3(1, 1, 1));
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  return { box, centre: sphere.center, radius: Math.max(sphere.radius, 1e-3) };
}

/** Frustum depth (distance centre → image plane): 4 % of the scene diameter, at most 0.6× the median spacing of neighbouring cameras. */
function frustumDepth(centres, radius) {
  let depth = 0.08 * radius;
  const m = Math.min(centres.length, 1500);
  if (m >= 2) {
    const nn = [];
    for (let i = 0; i < m; i++) {
      let best = Infinity;
      for (let j = 0; j < m; j++) if (j !== i) best = Math.min(best, centres[i].distanceTo(centres[j]));
      if (best > 0) nn.push(best);
    }
    nn.sort((a, b) => a - b);
    if (nn.length) depth = Math.min(depth, 0.6 * quantile(nn, 0.5));
  }
  return Math.max(depth, 0.01 * radius);
}

/** Camera-local geometry at unit depth: image corners (0,0), (w,0), (w,h), (0,h) px through K. */
function unitCorners(e) {
  const K = e.intrinsics.K, w = e.intrinsics.width, h = e.intrinsics.height;
  const fx = K[0][0], fy = K[1][1], cx = K[0][2], cy = K[1][2];
  return [[0, 0], [w, 0], [w, h], [0, h]].map(([u, v]) => new THREE.Vector3((u - cx) / fx, (v - cy) / fy, 1));
}

function buildFrustum(e, opacity) {
  const c = unitCorners(e);
  const o = new THREE.Vector3();
  // "up" marker outside the edge that is the photo's top as shown (the stored top, unless EXIF
  // Orientation turns it: a portrait photo stored sideways has its top at the left or right)
  const tw = c[1].x - c[0].x, th = c[3].y - c[0].y, v = SHOWN_UP[e.exif_orientation] || SHOWN_UP[1];
  const mid = new THREE.Vector3(v[0] > 0 ? c[1].x : v[0] < 0 ? c[0].x : (c[0].x + c[1].x) / 2,
                                v[1] > 0 ? c[3].y : v[1] < 0 ? c[0].y : (c[0].y + c[3].y) / 2, 1);
  const side = v[0] !== 0, along = side ? new THREE.Vector3(0, 0.12 * th, 0) : new THREE.Vector3(0.12 * tw, 0, 0);
  const outward = new THREE.Vector3(v[0], v[1], 0).multiplyScalar(0.12 * (side ? tw : th));
  const tri = [mid.clone().sub(along), mid.clone().add(along), mid.clone().add(outward)];
  const wirePts = [o, c[0], o, c[1], o, c[2], o, c[3], c[0], c[1], c[1], c[2], c[2], c[3], c[3], c[0],
                   tri[0], tri[1], tri[1], tri[2], tri[2], tri[0]];
  const wire = new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(wirePts),
                                      new THREE.LineBasicMaterial({ color: COLOR.wire }));
  const planeGeo = new THREE.BufferGeometry().setFromPoints(c);
  planeGeo.setAttribute('uv', new THREE.Float32BufferAttribute([0, 1, 1, 1, 1, 0, 0, 0], 2));   // image top = v 1
  planeGeo.setIndex([0, 1, 2, 0, 2, 3]);
  const plane = new THREE.Mesh(planeGeo, new THREE.MeshBasicMaterial({ color: 0x777777, side: THREE.DoubleSide,
                                                                       transparent: true, opacity }));
  const pickGeo = new THREE.BufferGeometry().setFromPoints([o, ...c]);
  pickGeo.setIndex([0, 1, 2, 0, 2, 3, 0, 3, 4, 0, 4, 1, 1, 2, 3, 1, 3, 4]);
  const pick = new THREE.Mesh(pickGeo, new THREE.MeshBasicMaterial({ visible: false, side: THREE.DoubleSide }));
  pick.userData.name = e.image;
  const group = new THREE.Group();
  group.add(plane, wire, pick);
  group.matrixAutoUpdate = false;
  return { group, wire, plane, pick };
}

/** world_from_cam scaled by the frustum depth: x_world = C + d · R · x_unit. */
function placeFrustum(entry, depth) {
  const R = entry.e.R_world_from_cam, C = entry.centre;
  entry.f.group.matrix.set(R[0][0] * depth, R[0][1] * depth, R[0][2] * depth, C.x,
                           R[1][0] * depth, R[1][1] * depth, R[1][2] * depth, C.y,
                           R[2][0] * depth, R[2][1] * depth, R[2][2] * depth, C.z,
                           0, 0, 0, 1);
  entry.f.group.matrixWorldNeedsUpdate = true;
}

// ---------- rendering and views ----------

let renderQueued = false;
function render() {
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => { renderQueued = false; renderNow(); });
}
function renderNow() { renderer.render(scene, camera); }

function resize() {
  const box = $('view').getBoundingClientRect();
  const w = Math.max(1, Math.floor(box.width)), h = Math.max(1, Math.floor(box.height));
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  render();
}

function setNear() {
  camera.near = Math.max(0.05 * state.depth, 1e-4);
  camera.far = 60 * state.radius + camera.position.distanceTo(state.centre);
  camera.updateProjectionMatrix();
}

function flyTo(pos, target, fov, animate) {
  const p0 = camera.position.clone(), t0 = controls.target.clone(), f0 = camera.fov;
  const finish = () => { viewer.animating = false; controls.enabled = true; setNear(); controls.update(); render(); };
  if (!animate) {
    camera.position.copy(pos); controls.target.copy(target); camera.fov = fov;
    finish();
    return;
  }
  const start = performance.now(), ms = 700;
  viewer.animating = true;
  controls.enabled = false;
  const tick = (now) => {
    const a = Math.min(1, (now - start) / ms), k = a < 0.5 ? 2 * a * a : 1 - (-2 * a + 2) ** 2 / 2;
    camera.position.lerpVectors(p0, pos, k);
    controls.target.lerpVectors(t0, target, k);
    camera.fov = f0 + (fov - f0) * k;
    setNear();
    controls.update();
    renderNow();
    if (a < 1) requestAnimationFrame(tick); else finish();
  };
  requestAnimationFrame(tick);
}

/** Two unit vectors spanning the horizontal plane (⟂ up); for ENU: east, north. */
function horizontalBasis(up) {
  const e1 = new THREE.Vector3(1, 0, 0).addScaledVector(up, -up.x);
  if (e1.lengthSq() < 1e-6) e1.set(0, 1, 0).addScaledVector(up, -up.y);
  e1.normalize();
  return [e1, new THREE.Vector3().crossVectors(up, e1).normalize()];
}

/** Horizontal direction the home view looks from: across the long axis of the camera path (a street, a
 *  façade run), on the side behind the cameras and turned 40° towards where they come from; from behind the cameras when the path is not elongated;
 *  from the south (ENU −y) when there is nothing to go by. */
function homeSide() {
  const up = state.up, [e1, e2] = horizontalBasis(up);
  const fwd = new THREE.Vector3();
  for (const en of state.entries) fwd.add(new THREE.Vector3(...en.e.R_world_from_cam.map((r) => r[2])));
  fwd.addScaledVector(up, -fwd.dot(up));
  const pts = state.entries.map((en) => en.centre);
  let major = null;
  if (pts.length >= 2) {
    const m = pts.reduce((a, p) => a.add(p), new THREE.Vector3()).divideScalar(pts.length);
    let cxx = 0, cyy = 0, cxy = 0;
    for (const p of pts) {
      const d = p.clone().sub(m), x = d.dot(e1), y = d.dot(e2);
      cxx += x * x; cyy += y * y; cxy += x * y;
    }
    const tr = cxx + cyy, det = cxx * cyy - cxy * cxy, l1 = tr / 2 + Math.sqrt(Math.max(tr * tr / 4 - det, 0)), l2 = tr - l1;
    if (l1 > 1e-9 && l1 > 2.25 * Math.max(l2, 0)) {          // axis ratio > 1.5
      const th = 0.5 * Math.atan2(2 * cxy, cxx - cyy);
      major = e1.clone().multiplyScalar(Math.cos(th)).addScaledVector(e2, Math.sin(th));
    }
  }
  if (major) {             // across the path, turned 40° towards behind the cameras so that their photos show
    const side = new THREE.Vector3().crossVectors(up, major).normalize();
    if (side.dot(fwd) > 0) side.negate();
    const behind = major.clone().multiplyScalar(fwd.dot(major) > 0 ? -1 : 1);
    return side.multiplyScalar(Math.cos(0.7)).addScaledVector(behind, Math.sin(0.7)).normalize();
  }
  if (fwd.lengthSq() > 1e-6) return fwd.normalize().negate();
  return e2.clone().negate();
}

/** The whole scene: from homeSide(), 35° above the horizon, the scene box fitted in the view. */
function homeView(animate) {
  const up = state.up, c = state.centre;
  const dir = homeSide().multiplyScalar(Math.cos(0.61)).addScaledVector(up, Math.sin(0.61)).normalize();
  const right = new THREE.Vector3().crossVectors(dir.clone().negate(), up).normalize();
  const upv = new THREE.Vector3().crossVectors(right, dir.clone().negate()).normalize();
  const fov = 50, tanV = Math.tan(THREE.MathUtils.degToRad(fov / 2)), tanH = tanV * camera.aspect;
  const b = state.box;
  let dist = 0;
  for (const x of [b.min.x, b.max.x]) for (const y of [b.min.y, b.max.y]) for (const z of [b.min.z, b.max.z]) {
    const p = new THREE.Vector3(x, y, z).sub(c);
    const along = p.dot(dir);
    dist = Math.max(dist, along + Math.abs(p.dot(right)) / tanH, along + Math.abs(p.dot(upv)) / tanV);
  }
  dist = Math.max(1.05 * dist, 1e-3);
  flyTo(c.clone().addScaledVector(dir, dist), c.clone(), fov, animate);
}

/** Look through a photo's camera: from its centre along its optical axis, the photo fitted in the view. */
function lookThrough(en, animate) {
  const R = en.e.R_world_from_cam, K = en.e.intrinsics.K;
  const fwd = new THREE.Vector3(R[0][2], R[1][2], R[2][2]).normalize();
  const ahead = state.centre.clone().sub(en.centre).dot(fwd);
  const dist = Math.max(3 * state.depth, 0.3 * state.radius, ahead);
  const w = en.e.intrinsics.width, h = en.e.intrinsics.height;
  // the view is upright as the photo is shown: one stored turned (EXIF 5–8) is as wide as it is stored high
  const turned = (en.e.exif_orientation || 1) >= 5;
  const tanV = turned ? w / (2 * K[0][0]) : h / (2 * K[1][1]), tanH = turned ? h / (2 * K[1][1]) : w / (2 * K[0][0]);
  const fov = THREE.MathUtils.clamp(2 * THREE.MathUtils.radToDeg(Math.atan(Math.max(tanV, tanH / camera.aspect))) * 1.04, 5, 140);
  flyTo(en.centre.clone(), en.centre.clone().addScaledVector(fwd, dist), fov, animate);
}

// ---------- selection, panel, list ----------

function fmt(x, d = 2) { return x === null || x === undefined || !Number.isFinite(x) ? '–' : x.toFixed(d); }

function showPanel(en) {
  const e = en.e;
  $('photo').hidden = false;
  $('photo-none').hidden = true;
  const img = $('photo-img');
  const shown = e.thumbnail_shown || e.thumbnail;   // turned as the photo is shown (EXIF Orientation)
  if (shown) { img.src = '/model/' + shown; img.hidden = false; } else { img.removeAttribute('src'); img.hidden = true; }
  $('photo-name').textContent = e.image;
  const c = e.center_m, K = e.intrinsics.K;
  const rows = [['captured', e.capture_time || 'unknown'],
                ['position', state.frame === 'enu'
                  ? `E ${fmt(c[0])} m · N ${fmt(c[1])} m · U ${fmt(c[2])} m`
                  : `x ${fmt(c[0], 3)} · y ${fmt(c[1], 3)} · z ${fmt(c[2], 3)} (SfM units)`]];
  if (e.gps) {
    rows.push(['GPS', `${fmt(e.gps.lat_deg, 6)}°, ${fmt(e.gps.lon_deg, 6)}°` + (e.gps.alt_m !== null && e.gps.alt_m !== undefined ? `, ${fmt(e.gps.alt_m, 1)} m` : '')]);
    // the fix's stated accuracy (EXIF, or an RTK drone's XMP) and its RTK solution
    const acc = e.gps.accuracy_m, rtk = e.gps.rtk;
    if ((acc !== null && acc !== undefined) || rtk) {
      rows.push(['GPS accuracy', (rtk ? `RTK ${rtk}` : '') + (acc !== null && acc !== undefined
        ? `${rtk ? ', ' : ''}± ${acc < 1 ? `${fmt(100 * acc, 1)} cm` : `${fmt(acc, 1)} m`}` : '')]);
    }
  }
  // the camera's distance from its own GPS fix (cameras.json; older models: the GPS fit's residuals)
  const res = e.gps_residual_m ?? (state.report && state.report.georegistration && state.report.georegistration.method === 'gps'
    ? (state.report.georegistration.per_item_residual_m || {})[e.image] : undefined);
  if (res !== undefined && res !== null) {
    const flat = state.cams.gps_residual === 'horizontal' || (e.gps && (e.gps.alt_m === null || e.gps.alt_m === undefined));
    rows.push(['GPS residual', `${fmt(res)} m` + (flat ? ' (horizontal)' : '')]);
  }
  rows.push(['camera', `${e.intrinsics.model} ${e.intrinsics.width}×${e.intrinsics.height} px, f ${fmt(K[0][0], 0)} px`]);
  if (e.points_observed !== undefined) rows.push(['points seen', String(e.points_observed)]);
  const dl = $('photo-info');
  dl.replaceChildren();
  for (const [k, v] of rows) {
    const dt = document.createElement('dt'), dd = document.createElement('dd');
    dt.textContent = k; dd.textContent = v;
    dl.append(dt, dd);
  }
}

/** Highlight a photo, show its panel and look through its camera; false when no such photo. */
function select(name, animate) {
  const en = state.byName.get(name);
  if (!en) return false;
  const prev = viewer.selected && state.byName.get(viewer.selected);
  if (prev) { prev.f.wire.material.color.setHex(prev.colour); prev.li.classList.remove('selected'); }
  en.f.wire.material.color.setHex(COLOR.selected);
  en.li.classList.add('selected');
  en.li.scrollIntoView({ block: 'nearest' });
  viewer.selected = name;
  document.body.dataset.selected = name;
  showPanel(en);
  lookThrough(en, animate);
  return true;
}

function step(delta) {
  // the next (delta +1) or previous (-1) photo among those shown: a capture day unticked hides its photos
  const n = state.entries.length;
  if (!n) return;
  let i = viewer.selected ? state.entries.findIndex((en) => en.e.image === viewer.selected) : (delta > 0 ? -1 : 0);
  for (let k = 0; k < n; k++) {
    i = (i + delta + n) % n;
    if (state.entries[i].f.group.visible) { select(state.entries[i].e.image, true); return; }
  }
}

function clearSelection() {
  const prev = viewer.selected && state.byName.get(viewer.selected);
  if (prev) { prev.f.wire.material.color.setHex(prev.colour); prev.li.classList.remove('selected'); }
  viewer.selected = null;
  delete document.body.dataset.selected;
  $('photo').hidden = true;
  $('photo-none').hidden = false;
  homeView(true);
}

/** Show or hide the photos of one capture day (frustums and list entries); false for an unknown day. */
function showDay(day, on) {
  const d = viewer.days.find((x) => x.day === day);
  if (!d) return false;
  d.shown = !!on;
  for (const en of state.entries) {
    if (en.day !== day) continue;
    en.f.group.visible = d.shown;
    en.li.hidden = !d.shown;
  }
  const box = document.querySelector(`#days input[data-day="${day}"]`);
  if (box) box.checked = d.shown;
  render();
  return true;
}

/** The capture days of the photos: a colour each, and a legend with a check box each (shown when > 1 day). */
function buildDays(entries) {
  const counts = new Map();
  for (const en of entries) counts.set(en.day, (counts.get(en.day) || 0) + 1);
  const days = [...counts.keys()].sort();
  viewer.days = days.map((day, i) => ({ day, photos: counts.get(day), shown: true,
                                        colour: '#' + DAY_COLOURS[i % DAY_COLOURS.length].toString(16).padStart(6, '0') }));
  const colourOf = new Map(days.map((day, i) => [day, DAY_COLOURS[i % DAY_COLOURS.length]]));
  for (const en of entries) {
    en.colour = colourOf.get(en.day);
    en.f.wire.material.color.setHex(en.colour);
    en.li.style.borderLeft = `4px solid #${en.colour.toString(16).padStart(6, '0')}`;
  }
  const box = $('days');
  if (days.length < 2) { box.hidden = true; return; }
  box.hidden = false;
  for (const d of viewer.days) {
    const label = document.createElement('label');
    const cb = document.createElement('input');
    cb.type = 'checkbox'; cb.checked = true; cb.dataset.day = d.day;
    cb.addEventListener('change', () => showDay(d.day, cb.checked));
    const sw = document.createElement('span');
    sw.className = 'swatch'; sw.style.background = d.colour;
    label.append(cb, sw, document.createTextNode(`${d.day} (${d.photos})`));
    box.append(label);
  }
}

function listEntry(e) {
  const li = document.createElement('li');
  li.dataset.image = e.image;
  li.title = e.file || e.image;
  const img = document.createElement('img');
  img.alt = '';
  if (state.cams.images.length > 200) img.loading = 'lazy';   // long logs: list thumbnails load as they scroll in
  if (e.thumbnail_shown || e.thumbnail) img.src = '/model/' + (e.thumbnail_shown || e.thumbnail);
  const txt = document.createElement('div');
  const name = document.createElement('div'), time = document.createElement('div');
  name.className = 'name'; name.textContent = e.image;
  time.className = 'time'; time.textContent = e.capture_time || '';
  txt.append(name, time);
  li.append(img, txt);
  li.tabIndex = 0;                               // reachable by Tab, chosen by Enter or Space
  li.setAttribute('role', 'button');
  li.setAttribute('aria-label', `photo ${e.image}`);
  li.addEventListener('click', () => select(e.image, true));
  li.addEventListener('keydown', (ev) => {
    if (ev.key === 'Enter' || ev.key === ' ') { ev.preventDefault(); select(e.image, true); }
  });
  return li;
}

function showStats(report, nPoints) {
  const b = (v) => `<b>${escapeHtml(v)}</b>`, n = (v) => (Number.isFinite(v) ? v.toLocaleString('en') : '–');
  const parts = [];
  if (report) {
    parts.push(`${b(n(report.images_registered))}/${escapeHtml(n(report.images_total))} photos registered`);
    parts.push(`${b(n(nPoints))} points`);
    parts.push(`reprojection error ${b(fmt(report.mean_reprojection_error_px))} px`);
    const g = report.georegistration || {};
    if (g.method && g.method !== 'none') {
      parts.push(`georegistration ${b(g.method)}: median residual ${b(fmt(g.residual_median_m))} m` +
                 (g.pairs ? ` (${escapeHtml(g.inliers)}/${escapeHtml(g.pairs)} inliers)` : ''));
    } else {
      parts.push(`no georegistration${g.reason ? ': ' + escapeHtml(g.reason) : ''}`);
    }
  } else {
    parts.push(`${b(state.entries.length)} cameras`, `${b(n(nPoints))} points`, 'no report.json');
  }
  $('stats').innerHTML = parts.join(' · ');
  viewer.statsShown = true;
  const fr = $('frame');
  fr.textContent = state.frame === 'enu' ? 'ENU metres (z up)' : 'SfM frame (no scale)';
  fr.className = 'pill ' + state.frame;
}

function escapeHtml(s) { return String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' })[c]); }

/** CSS pixels (relative to the canvas) of the centre of a photo's image plane, or null (tests click there). */
function screenOf(name) {
  const en = state.byName.get(name);
  if (!en) return null;
  const c = unitCorners(en.e).reduce((a, v) => a.add(v), new THREE.Vector3()).divideScalar(4);
  const p = c.applyMatrix4(en.f.group.matrix).project(camera);
  if (p.z < -1 || p.z > 1) return null;
  const r = renderer.domElement.getBoundingClientRect();
  return { x: (p.x + 1) / 2 * r.width, y: (1 - p.y) / 2 * r.height };
}

// ---------- controls of the page ----------

function wireControls() {
  const bind = (id, fn, digits) => {
    const el = $(id), out = $(id + '-out');
    el.addEventListener('input', () => { const v = parseFloat(el.value); out.textContent = v.toFixed(digits); fn(v); render(); });
  };
  bind('point-size', (v) => { if (points) points.material.size = v; }, 1);
  bind('cam-size', (v) => {
    state.depth = state.baseDepth * v;
    for (const en of state.entries) placeFrustum(en, state.depth);
    setNear();
  }, 1);
  bind('photo-opacity', (v) => { for (const en of state.entries) en.f.plane.material.opacity = v; }, 2);
  $('prev').addEventListener('click', () => step(-1));
  $('next').addEventListener('click', () => step(1));
  $('home').addEventListener('click', () => clearSelection());
  window.addEventListener('keydown', (ev) => {
    if (ev.target instanceof HTMLInputElement) return;
    if (ev.key === 'ArrowRight') { step(1); ev.preventDefault(); }
    else if (ev.key === 'ArrowLeft') { step(-1); ev.preventDefault(); }
    else if (ev.key === 'Escape') clearSelection();
  });
  // a click (not a drag) on a frustum selects it
  const canvas = renderer.domElement, ray = new THREE.Raycaster(), down = { x: 0, y: 0 };
  canvas.addEventListener('pointerdown', (ev) => { down.x = ev.clientX; down.y = ev.clientY; });
  canvas.addEventListener('pointerup', (ev) => {
    if (Math.hypot(ev.clientX - down.x, ev.clientY - down.y) > 4 || ev.button !== 0) return;
    const r = canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((ev.clientX - r.left) / r.width) * 2 - 1, -((ev.clientY - r.top) / r.height) * 2 + 1);
    ray.setFromCamera(ndc, camera);
    const hit = ray.intersectObjects(pickables, false).find((h) => h.object.userData.name !== viewer.selected &&
                                                                  state.byName.get(h.object.userData.name).f.group.visible);
    if (hit) { select(hit.object.userData.name, true); return; }
    if (state.plan && state.plan.visible) {     // else an element of the plan: show what it is
      const h = ray.intersectObject(state.plan, false)[0];
      showElement(h ? elementOfVertex(h.face.a) : null);
    }
  });
}

// ---------- start ----------

function fail(err) {
  viewer.error = String(err && err.message ? err.message : err);
  document.body.dataset.ready = 'error';
  const m = $('message');
  m.textContent = 'The model could not be shown: ' + viewer.error;
  m.hidden = false;
  $('stats').textContent = 'error';
  console.error(err);
}

// ---------- the as-planned model (sitelens progress) ----------

const STATE_LABEL = { on_schedule: 'on schedule', ahead: 'ahead', behind: 'behind', not_due: 'not due',
                      built: 'built', not_built: 'not built', not_observed: 'not observed' };

function showPlan(on) {
  if (!state.plan) return false;
  state.plan.visible = !!on;
  $('plan-show').checked = !!on;
  viewer.plan.shown = !!on;
  render();
  return true;
}

/** The element whose vertex range in plan.ply holds vertex v. */
function elementOfVertex(v) {
  return (state.planElements || []).find((e) => e.plan_ply_vertices && v >= e.plan_ply_vertices[0] && v < e.plan_ply_vertices[1]);
}

function showElement(e) {
  const dl = $('plan-element');
  if (!e) { dl.hidden = true; viewer.plan.selected = null; return; }
  const rows = [['element', e.name || e.guid], ['class', e.ifc_class], ['storey', e.storey],
                ['state', STATE_LABEL[e.state] || e.state],
                ['as-built points', e.expected_points ? `${e.points} of ${Math.round(e.expected_points)} expected` : e.points],
                ['planned finish', e.planned_finish], ['GlobalId', e.guid]];
  dl.innerHTML = rows.filter(([, v]) => v !== null && v !== undefined && v !== '')
    .map(([k, v]) => `<dt>${escapeHtml(k)}</dt><dd>${escapeHtml(v)}</dd>`).join('');
  dl.hidden = false;
  viewer.plan.selected = e.guid;
}

/** CSS px of an element's centre (mean of its vertices), or null when it is behind the camera. */
function screenOfElement(guid) {
  const e = (state.planElements || []).find((x) => x.guid === guid);
  if (!e || !state.plan) return null;
  const pos = state.plan.geometry.getAttribute('position'), c = new THREE.Vector3();
  for (let i = e.plan_ply_vertices[0]; i < e.plan_ply_vertices[1]; i++) c.add(new THREE.Vector3().fromBufferAttribute(pos, i));
  c.divideScalar(Math.max(1, e.plan_ply_vertices[1] - e.plan_ply_vertices[0])).project(camera);
  if (c.z < -1 || c.z > 1) return null;
  const r = renderer.domElement.getBoundingClientRect();
  return { x: (c.x + 1) / 2 * r.width, y: (1 - c.y) / 2 * r.height };
}

/** The plan's mesh (colours per state) and its legend, when the model folder has progress output. */
async function loadPlan() {
  if (document.body.dataset.progress !== '1') return;   // the page says whether `sitelens progress` ran
  const prog = await getJSON('/model/progress/progress.json', true);
  if (!prog) return;
  const geometry = await loadPLY('/model/progress/plan.ply');
  if (!geometry.getAttribute('normal')) geometry.computeVertexNormals();
  const mat = new THREE.MeshLambertMaterial({ vertexColors: true, transparent: true, side: THREE.DoubleSide,
                                              opacity: parseFloat($('plan-opacity').value), depthWrite: false });
  state.plan = new THREE.Mesh(geometry, mat);
  scene.add(state.plan);
  scene.add(new THREE.AmbientLight(0xffffff, 1.5));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.copy(state.up).multiplyScalar(state.radius * 3).add(new THREE.Vector3(state.radius, state.radius * 0.5, 0));
  scene.add(sun);
  const colourOf = {};
  for (const e of prog.elements || []) if (e.colour && !(e.state in colourOf)) colourOf[e.state] = e.colour;
  const ul = $('plan-states');
  for (const [st, n] of Object.entries(prog.states || {})) {
    const li = document.createElement('li');
    const c = colourOf[st] || [128, 128, 128];
    li.innerHTML = `<span class="swatch" style="background: rgb(${c.join(',')})"></span>${escapeHtml(STATE_LABEL[st] || st)} <b>${n}</b>`;
    li.dataset.state = st;
    ul.append(li);
  }
  const a = prog.alignment || {};
  $('plan-note').textContent = `${(prog.elements || []).length} elements, placed by ${a.method || '?'}` +
    (prog.as_of ? `, schedule read on ${prog.as_of}` : '');
  $('plan').hidden = false;
  $('plan-show').addEventListener('change', (ev) => showPlan(ev.target.checked));
  $('plan-opacity').addEventListener('input', (ev) => {
    mat.opacity = parseFloat(ev.target.value);
    $('plan-opacity-out').textContent = mat.opacity.toFixed(2);
    render();
  });
  state.planElements = prog.elements || [];
  viewer.plan = { elements: state.planElements.length, states: prog.states || {}, shown: true, selected: null };
}

async function main() {
  renderer = new THREE.WebGLRenderer({ canvas: $('canvas'), antialias: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0x161a23);
  // report.json only where the page says the model has one (no 404 in the console otherwise)
  const wantReport = document.body.dataset.report !== '0';
  const [cams, report, geometry] = await Promise.all([getJSON('/model/cameras.json'),
                                                      wantReport ? getJSON('/model/report.json', true) : null,
                                                      loadPLY('/model/points.ply')]);
  state.cams = cams; state.report = report; state.frame = cams.frame === 'enu' ? 'enu' : 'sfm';
  state.up = sceneUp(cams);

  scene = new THREE.Scene();
  const pos = geometry.getAttribute('position');
  viewer.points = pos ? pos.count : 0;
  const sizeInput = $('point-size');      // sparse models get bigger points
  sizeInput.value = viewer.points < 5000 ? 4 : viewer.points < 200000 ? 3 : 2;
  $('point-size-out').textContent = parseFloat(sizeInput.value).toFixed(1);
  const ptsMat = new THREE.PointsMaterial({ size: parseFloat(sizeInput.value), sizeAttenuation: false,
                                            vertexColors: !!geometry.getAttribute('color'), color: geometry.getAttribute('color') ? 0xffffff : 0xb0b8c8 });
  points = new THREE.Points(geometry, ptsMat);
  scene.add(points);

  const images = [...cams.images].sort((a, b) => String(a.capture_time || '').localeCompare(String(b.capture_time || '')) ||
                                                 a.image.localeCompare(b.image));
  const centres = images.map((e) => new THREE.Vector3(...e.center_m));
  const b = sceneBounds(pos, centres);
  state.box = b.box; state.centre = b.centre; state.radius = b.radius;
  state.baseDepth = state.depth = frustumDepth(centres, b.radius);

  camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1000);
  camera.up.copy(state.up);            // before the controls: they orbit about this axis
  controls = new OrbitControls(camera, renderer.domElement);
  controls.addEventListener('change', render);
  controls.screenSpacePanning = true;

  const opacity = parseFloat($('photo-opacity').value);
  const list = $('photos');
  const textures = [];
  images.forEach((e, i) => {
    const en = { e, centre: centres[i], f: buildFrustum(e, opacity), li: listEntry(e), day: dayOf(e), colour: COLOR.wire };
    placeFrustum(en, state.depth);
    scene.add(en.f.group);
    pickables.push(en.f.pick);
    state.entries.push(en);
    state.byName.set(e.image, en);
    list.append(en.li);
    if (e.thumbnail) {
      textures.push(loadTexture('/model/' + e.thumbnail).then((t) => {
        en.f.plane.material.map = t;
        en.f.plane.material.color.setHex(0xffffff);
        en.f.plane.material.needsUpdate = true;
      }, (err) => console.warn(`${e.thumbnail}: not loaded`, err)));
    }
  });
  buildDays(state.entries);
  viewer.frustums = state.entries.length;
  $('n-photos').textContent = String(state.entries.length);
  showStats(report, viewer.points);
  wireControls();
  new ResizeObserver(resize).observe($('view'));
  resize();
  homeView(false);
  await Promise.all([...textures, loadPlan()]);
  const wanted = new URLSearchParams(location.search).get('select');
  if (wanted && !select(wanted, false)) console.warn(`select=${wanted}: no such registered photo`);
  renderNow();
  viewer.ready = true;
  document.body.dataset.ready = '1';
}

main().catch(fail);
