// fmatch view: two shapes side by side, one camera for both (linked orbit / zoom / pan).
// Data: the JSON in #fmatch-data (base64 typed arrays, see view.py). three.js: the vendored
// module build, from #three-src (inlined) or window.FMATCH_THREE_SRC (a classic script beside
// the page), imported from a Blob URL so that the page works from file:// without a network.
const data = JSON.parse(document.getElementById("fmatch-data").textContent);
const stateEl = document.getElementById("fmatch-state");
const state = { ready: false, mode: "colour", selected: null };
const publish = () => { stateEl.textContent = JSON.stringify(state); };
const note = (msg) => { document.getElementById("note").textContent = msg; };

function bytes(b64) {
  const s = atob(b64), out = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
  return out;
}
const f32 = (b) => new Float32Array(bytes(b).buffer);
const f64 = (b) => new Float64Array(bytes(b).buffer);
const i32 = (b) => new Int32Array(bytes(b).buffer);
const u16 = (b) => new Uint16Array(bytes(b).buffer);
const u32 = (b) => new Uint32Array(bytes(b).buffer);

let THREE;
try {
  const src = window.FMATCH_THREE_SRC ?? document.getElementById("three-src").textContent;
  THREE = await import(URL.createObjectURL(new Blob([src], { type: "text/javascript" })));
} catch (err) {
  state.error = "three.js did not load: " + err;
  note(state.error);
  publish();
  throw err;
}

const MODES = { colour: 0, checker: 1, error: 2 };
const params = new URLSearchParams(location.hash.slice(1));

// ---------------------------------------------------------------------------- errors and title
let title = data.title;
if (data.errors) {
  const e = f64(data.errors.values);
  let sum = 0;
  for (let i = 0; i < e.length; i++) sum += e[i];
  state.mean_error_x100 = (100 * sum) / e.length;
  state.n_errors = e.length;
  title += ` · mean geodesic error ${state.mean_error_x100.toFixed(2)} (×100, unit area)`;
  const bar = document.getElementById("bar");
  bar.style.background = data.errors.bar;
  bar.querySelector(".top").textContent = "≥ " + data.errors.vmax_x100;
  document.querySelector('button[data-mode="error"]').hidden = false;
}
document.getElementById("title").textContent = title;
document.title = title;
if (data.index_href) {
  const a = document.createElement("a");
  a.href = data.index_href;
  a.textContent = "← all pairs";
  document.querySelector("header").prepend(a);
}

// ---------------------------------------------------------------------------- shapes
const VERT = `
attribute vec3 rgb; attribute vec3 heat; attribute vec3 coord;
varying vec3 vRgb; varying vec3 vHeat; varying vec3 vCoord; varying vec3 vNormal;
uniform float pointSize;
void main() {
  vRgb = rgb; vHeat = heat; vCoord = coord;
  vNormal = normalMatrix * normal;
  gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
  gl_PointSize = pointSize;
}`;
const FRAG = `
uniform int mode; uniform float lit;
varying vec3 vRgb; varying vec3 vHeat; varying vec3 vCoord; varying vec3 vNormal;
void main() {
  vec3 c = vRgb;
  if (mode == 1) {
    vec3 q = floor(vCoord);
    c = mod(q.x + q.y + q.z, 2.0) < 0.5 ? 0.25 * vRgb + 0.03 : mix(vRgb, vec3(1.0), 0.6);
  } else if (mode == 2) {
    c = vHeat;
  }
  float shade = 1.0;
  if (lit > 0.5) shade = 0.3 + 0.7 * abs(normalize(vNormal).z);
  gl_FragColor = vec4(c * shade, 1.0);
}`;

function makeShape(s) {
  const g = new THREE.BufferGeometry();
  const pos = f32(s.positions);
  g.setAttribute("position", new THREE.BufferAttribute(pos, 3));
  const rgb = new THREE.BufferAttribute(bytes(s.rgb), 3, true);
  g.setAttribute("rgb", rgb);
  g.setAttribute("heat", s.heat ? new THREE.BufferAttribute(bytes(s.heat), 3, true) : rgb);
  g.setAttribute("coord", new THREE.BufferAttribute(f32(s.coords), 3));
  g.computeBoundingBox();
  const centre = g.boundingBox.getCenter(new THREE.Vector3());
  g.translate(-centre.x, -centre.y, -centre.z);
  const points = s.n_faces === 0;
  if (points) {
    g.setAttribute("normal", new THREE.BufferAttribute(new Float32Array(pos.length), 3));
  } else {
    g.setIndex(new THREE.BufferAttribute(s.index_type === "u16" ? u16(s.faces) : u32(s.faces), 1));
    g.computeVertexNormals();
  }
  g.computeBoundingSphere();
  const mat = new THREE.ShaderMaterial({
    vertexShader: VERT, fragmentShader: FRAG, side: THREE.DoubleSide,
    uniforms: { mode: { value: 0 }, lit: { value: points ? 0 : 1 }, pointSize: { value: 3 } },
  });
  const obj = points ? new THREE.Points(g, mat) : new THREE.Mesh(g, mat);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf3f3f1);
  scene.add(obj);
  const orig = s.orig ? i32(s.orig) : null;
  let map = null;
  if (s.map) {
    const target = i32(s.map.target);
    map = { target, display: s.map.target_display ? i32(s.map.target_display) : target };
  }
  return { s, g, obj, mat, scene, points, orig, map, original: (d) => (orig ? orig[d] : d) };
}

const A = makeShape(data.a), B = makeShape(data.b);
const radius = Math.max(A.g.boundingSphere.radius, B.g.boundingSphere.radius) || 1;
for (const [sh, id, what] of [[A, "label-a", "coloured through the map"], [B, "label-b", "reference colours"]]) {
  const s = sh.s;
  const n = s.decimated ? `${s.n_original} vertices, ${s.n} shown` : `${s.n_original} vertices`;
  const el = document.getElementById(id);
  el.textContent = `${id === "label-a" ? "A" : "B"}: ${s.name} · ${n} · ${what}`;
  el.title = el.textContent;
}
const baseNote = A.s.decimated || B.s.decimated
  ? `Decimated for display (over ${data.display_limit} vertices): a click reports the original vertex ` +
    "the picked display vertex stands for and marks the display vertex nearest its match."
  : "";
const errorNote = data.errors && data.errors.covered < 1
  ? ` ${(100 * data.errors.covered).toFixed(0)}% of A's vertices have ground truth; the others show the error ` +
    "of the nearest one that has. The mean is over the ground-truth pairs."
  : "";

// selection markers
const markerGeo = new THREE.SphereGeometry(radius * 0.022, 20, 14);
const markerMat = new THREE.MeshBasicMaterial({ color: 0xff00aa });
const markerA = new THREE.Mesh(markerGeo, markerMat), markerB = new THREE.Mesh(markerGeo, markerMat);
markerA.visible = markerB.visible = false;
A.scene.add(markerA);
B.scene.add(markerB);

// ---------------------------------------------------------------------------- renderer and camera
const canvas = document.getElementById("canvas");
let renderer;
try {
  renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
} catch (err) {
  state.error = "WebGL is not available in this browser: " + err.message;
  note(state.error);
  publish();
  throw err;
}
renderer.setPixelRatio(window.devicePixelRatio || 1);
const camera = new THREE.PerspectiveCamera(30, 1, radius * 0.01, radius * 100);
const UP = new THREE.Vector3(...data.up), RIGHT = new THREE.Vector3(...data.right);
const BACK = new THREE.Vector3(...data.depth).negate();   // the viewer sits on -depth (as fmatch transfer's PNG)
const deg = (k) => (Number(params.get(k)) || 0) * Math.PI / 180;   // #az=..&el=.. start angles
const home = () => ({ az: deg("az"), el: deg("el"), dist: (1.08 * radius) / Math.sin((15 * Math.PI) / 180), pan: new THREE.Vector3() });
let view = home();

function place() {
  const ce = Math.cos(view.el);
  const dir = BACK.clone().multiplyScalar(ce * Math.cos(view.az))
    .addScaledVector(RIGHT, ce * Math.sin(view.az)).addScaledVector(UP, Math.sin(view.el));
  camera.position.copy(view.pan).addScaledVector(dir, view.dist);
  camera.up.copy(UP);
  camera.lookAt(view.pan);
  camera.updateMatrixWorld();
}

let size = { w: 1, h: 1 };
function resize() {
  const r = canvas.getBoundingClientRect();
  size = { w: Math.max(2, Math.floor(r.width)), h: Math.max(1, Math.floor(r.height)) };
  renderer.setSize(size.w, size.h, false);
  camera.aspect = size.w / 2 / size.h;
  camera.updateProjectionMatrix();
  draw();
}

function draw() {
  place();
  const half = Math.floor(size.w / 2);
  renderer.setScissorTest(true);
  for (const [sh, x, w] of [[A, 0, half], [B, half, size.w - half]]) {
    renderer.setViewport(x, 0, w, size.h);
    renderer.setScissor(x, 0, w, size.h);
    renderer.render(sh.scene, camera);
  }
}
let pending = false;
const redraw = () => { if (!pending) { pending = true; requestAnimationFrame(() => { pending = false; draw(); }); } };

// ---------------------------------------------------------------------------- modes
function setMode(mode) {
  if (!(mode in MODES) || (mode === "error" && !data.errors)) return;
  state.mode = mode;
  A.mat.uniforms.mode.value = B.mat.uniforms.mode.value = MODES[mode];
  if (mode === "error") B.mat.uniforms.mode.value = 0;   // the heat map lives on A; B keeps its colours
  for (const b of document.querySelectorAll(".modes button")) b.setAttribute("aria-pressed", String(b.dataset.mode === mode));
  document.getElementById("bar").hidden = mode !== "error";
  note((baseNote + (mode === "error" ? errorNote : "")).trim());
  publish();
  redraw();
}
for (const b of document.querySelectorAll(".modes button")) b.addEventListener("click", () => setMode(b.dataset.mode));

// ---------------------------------------------------------------------------- picking
const raycaster = new THREE.Raycaster();
raycaster.params.Points.threshold = radius * 0.01;

function pick(sh, ndc) {
  raycaster.setFromCamera(ndc, camera);
  const hit = raycaster.intersectObject(sh.obj, false)[0];
  if (!hit) return null;
  if (sh.points) return hit.index;
  const p = sh.g.attributes.position, q = new THREE.Vector3();
  let best = -1, bd = Infinity;
  for (const v of [hit.face.a, hit.face.b, hit.face.c]) {
    const d = q.fromBufferAttribute(p, v).distanceToSquared(hit.point);
    if (d < bd) { bd = d; best = v; }
  }
  return best;
}

function put(marker, sh, d) {
  marker.position.fromBufferAttribute(sh.g.attributes.position, d);
  marker.visible = true;
}

function select(side, d) {
  const [src, dst, mSrc, mDst] = side === "a" ? [A, B, markerA, markerB] : [B, A, markerB, markerA];
  const other = side === "a" ? "b" : "a";
  put(mSrc, src, d);
  const sel = { side, ["vertex_" + side]: src.original(d), ["display_" + side]: d };
  let text = `${side.toUpperCase()} vertex ${src.original(d)}`;
  if (src.map) {
    const t = src.map.target[d], td = src.map.display[d];
    put(mDst, dst, td);
    sel["vertex_" + other] = t;
    sel["display_" + other] = td;
    text += ` → ${other.toUpperCase()} vertex ${t}`;
  } else {
    mDst.visible = false;
    text += " (this page has no map B → A: fmatch view --map-ba)";
  }
  state.selected = sel;
  document.getElementById("info").textContent = text;
  publish();
  redraw();
}

// ---------------------------------------------------------------------------- linked orbit / zoom / pan
let drag = null;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("pointerdown", (e) => {
  drag = { x: e.clientX, y: e.clientY, x0: e.clientX, y0: e.clientY, pan: e.button === 2 || e.shiftKey, button: e.button };
  try { canvas.setPointerCapture(e.pointerId); } catch (_) { /* synthetic events */ }
});
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    const k = (2 * view.dist * Math.tan((camera.fov * Math.PI) / 360)) / size.h;
    const right = new THREE.Vector3().setFromMatrixColumn(camera.matrixWorld, 0);
    const up = new THREE.Vector3().setFromMatrixColumn(camera.matrixWorld, 1);
    view.pan.addScaledVector(right, -dx * k).addScaledVector(up, dy * k);
  } else {
    view.az -= dx * 0.008;
    view.el = Math.max(-1.5, Math.min(1.5, view.el + dy * 0.008));
  }
  redraw();
});
canvas.addEventListener("pointerup", (e) => {
  const d = drag;
  drag = null;
  if (!d || d.button !== 0 || Math.hypot(e.clientX - d.x0, e.clientY - d.y0) > 4) return;
  const r = canvas.getBoundingClientRect();
  const x = e.clientX - r.left, y = e.clientY - r.top, half = size.w / 2;
  const side = x < half ? "a" : "b";
  const ndc = new THREE.Vector2((((x - (side === "a" ? 0 : half)) / half) * 2) - 1, 1 - (y / size.h) * 2);
  place();
  const v = pick(side === "a" ? A : B, ndc);
  if (v !== null) select(side, v);
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  view.dist *= Math.exp(Math.max(-100, Math.min(100, e.deltaY)) * 0.002);
  redraw();
}, { passive: false });
window.addEventListener("keydown", (e) => {
  if (e.key === "r" || e.key === "R") { view = home(); redraw(); }
  const m = { 1: "colour", 2: "checker", 3: "error" }[e.key];
  if (m) setMode(m);
});
window.addEventListener("resize", resize);

// ---------------------------------------------------------------------------- start
resize();
setMode(params.get("mode") || "colour");
if (params.has("select")) {
  const want = Number(params.get("select"));   // an original vertex of A
  let d = -1;
  for (let i = 0; i < A.s.n; i++) if (A.original(i) === want) { d = i; break; }
  if (d >= 0) select("a", d);
}
state.ready = true;
publish();

// #selftest: click (real pointer events through the handlers above) on the vertex of A nearest
// the camera, and on B's when the page has a map B -> A; the result is in #fmatch-state.
function clickVertex(sh, d, offset) {
  place();
  const p = new THREE.Vector3().fromBufferAttribute(sh.g.attributes.position, d).project(camera);
  const r = canvas.getBoundingClientRect(), half = size.w / 2;
  const x = r.left + offset + ((p.x + 1) / 2) * half, y = r.top + ((1 - p.y) / 2) * size.h;
  const opts = { clientX: x, clientY: y, button: 0, buttons: 1, pointerId: 1, isPrimary: true, bubbles: true };
  canvas.dispatchEvent(new PointerEvent("pointerdown", opts));
  canvas.dispatchEvent(new PointerEvent("pointerup", { ...opts, buttons: 0 }));
}
function nearestCamera(sh) {
  place();
  const p = sh.g.attributes.position, v = new THREE.Vector3();
  let best = -1, bz = Infinity;
  for (let i = 0; i < p.count; i++) {
    v.fromBufferAttribute(p, i).applyMatrix4(camera.matrixWorldInverse);
    if (-v.z < bz) { bz = -v.z; best = i; }
  }
  return best;
}
if (params.has("selftest")) {
  const test = {};
  const da = nearestCamera(A);
  test.target_a = A.original(da);
  clickVertex(A, da, 0);
  test.click_a = state.selected;
  if (B.map) {
    const db = nearestCamera(B);
    test.target_b = B.original(db);
    clickVertex(B, db, size.w / 2);
    test.click_b = state.selected;
  }
  state.selftest = test;
  publish();
  draw();
}
