// The ToothSeg viewer: open a scan, watch its job, see the jaw coloured by FDI, cut teeth off
// with two clicks, correct numbers and save the labels.  It talks only to this service's API
// (/v1/...), with the API key typed into the page when auth is on.

import * as THREE from './vendor/three.module.js';
import { OrbitControls } from './vendor/OrbitControls.js';
import { parseGlb } from './glb.js';

const $ = (id) => document.getElementById(id);
const KEY_STORE = 'toothseg.apikey';
const POLL_MS = 400;

const state = {
  legend: null, // {colors: {"0": [r,g,b], "11": ...}, unknown: [r,g,b]}
  jobId: null,
  job: null,
  result: null,
  file: null, // the scan the user opened (null for ?job=ID)
  glb: null, // ArrayBuffer of the job's GLB
  geo: null, // {positions, indices, nv, nf, faceArea}
  labels: null, // Int32Array per vertex
  faceLabels: null, // Int32Array per face
  source: new Map(), // fdi -> 'automatic' | 'interactive' | 'corrected'
  confidence: new Map(),
  meshJob: null, // Promise of the /v1/meshes job id
  meshId: null,
  cutting: false,
  clicks: [],
  lastPartition: null,
  saved: null,
  dirty: false,
  ready: false,
};

class ApiError extends Error {
  constructor(status, doc) {
    super(doc?.detail || `HTTP ${status}`);
    this.status = status;
    this.doc = doc;
  }
}

function setPhase(phase, text) {
  document.body.dataset.phase = phase;
  if (text !== undefined) $('status').textContent = text;
}

async function api(path, opts = {}) {
  const headers = new Headers(opts.headers || {});
  const key = $('apikey').value.trim();
  if (key) headers.set('Authorization', `Bearer ${key}`);
  const r = await fetch(path, { ...opts, headers });
  if (!r.ok) {
    let doc = null;
    try { doc = await r.json(); } catch { /* not JSON */ }
    throw new ApiError(r.status, doc);
  }
  return r;
}

function explain(err) {
  if (err instanceof ApiError && err.status === 401) return 'The service needs an API key: enter it above.';
  return err.message || String(err);
}

const sleep = (ms) => new Promise((res) => setTimeout(res, ms));

// ---------------------------------------------------------------- colours

const srgbLinear = (c) => (c <= 0.04045 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4);

function rgbOf(fdi) {
  return state.legend.colors[String(fdi)] || state.legend.unknown;
}

const css = (rgb) => `rgb(${rgb[0]}, ${rgb[1]}, ${rgb[2]})`;

// ---------------------------------------------------------------- three.js scene

const canvas = $('canvas');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xffffff);
const camera = new THREE.PerspectiveCamera(35, 1, 0.1, 5000);
scene.add(camera);
// Lambert: out = albedo / pi * (ambient + direct * cos).  ambient + direct = pi, so a surface
// facing the camera shows exactly its legend colour and the rest is shaded.
scene.add(new THREE.AmbientLight(0xffffff, 0.45 * Math.PI));
const headlight = new THREE.DirectionalLight(0xffffff, 0.55 * Math.PI);
headlight.position.set(0, 0, 1);
camera.add(headlight);
const controls = new OrbitControls(camera, canvas);
controls.enableDamping = false;
const material = new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide });
let mesh = null;
const overlay = new THREE.Group();
scene.add(overlay);
let needsRender = true;

function resize() {
  const w = canvas.clientWidth;
  const h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
    needsRender = true;
  }
}

function loop() {
  resize();
  if (needsRender) {
    renderer.render(scene, camera);
    needsRender = false;
    state.frames = (state.frames || 0) + 1;
  }
  requestAnimationFrame(loop);
}
controls.addEventListener('change', () => { needsRender = true; });

function buildMesh(glb) {
  const { positions, normals, indices } = glb;
  const nv = positions.length / 3;
  const nf = indices.length / 3;
  // one vertex per face corner, so that each face has its own colour (crisp tooth borders)
  const pos = new Float32Array(nf * 9);
  const nor = new Float32Array(nf * 9);
  const faceArea = new Float64Array(nf);
  const a = new THREE.Vector3(), b = new THREE.Vector3(), c = new THREE.Vector3();
  for (let f = 0; f < nf; f++) {
    for (let k = 0; k < 3; k++) {
      const v = indices[3 * f + k];
      for (let d = 0; d < 3; d++) {
        pos[9 * f + 3 * k + d] = positions[3 * v + d];
        if (normals) nor[9 * f + 3 * k + d] = normals[3 * v + d];
      }
    }
    a.fromArray(pos, 9 * f); b.fromArray(pos, 9 * f + 3); c.fromArray(pos, 9 * f + 6);
    faceArea[f] = 0.5 * b.sub(a).cross(c.sub(a)).length();
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(pos, 3));
  if (normals) geometry.setAttribute('normal', new THREE.BufferAttribute(nor, 3));
  else geometry.computeVertexNormals();
  geometry.setAttribute('color', new THREE.BufferAttribute(new Float32Array(nf * 9), 3));
  geometry.computeBoundingSphere();
  if (mesh) { scene.remove(mesh); mesh.geometry.dispose(); }
  mesh = new THREE.Mesh(geometry, material);
  scene.add(mesh);
  state.geo = { positions, indices, nv, nf, faceArea };
  fitCamera(positions, geometry.boundingSphere);
}

function fitCamera(positions, sphere) {
  // look along the scan's vector area (sum of face normals): the occlusal side of an open jaw
  const { indices } = state.geo;
  const s = new THREE.Vector3();
  const a = new THREE.Vector3(), b = new THREE.Vector3(), c = new THREE.Vector3();
  for (let f = 0; f < indices.length / 3; f++) {
    a.fromArray(positions, 3 * indices[3 * f]);
    b.fromArray(positions, 3 * indices[3 * f + 1]);
    c.fromArray(positions, 3 * indices[3 * f + 2]);
    s.add(b.sub(a).cross(c.sub(a)));
  }
  const dir = s.lengthSq() > 0 ? s.normalize() : new THREE.Vector3(0, 0, 1);
  const up = Math.abs(dir.y) < 0.9 ? new THREE.Vector3(0, 1, 0) : new THREE.Vector3(1, 0, 0);
  up.sub(dir.clone().multiplyScalar(up.dot(dir))).normalize();
  const dist = sphere.radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2)) * 1.05;
  camera.up.copy(up);
  camera.position.copy(sphere.center).addScaledVector(dir, dist);
  camera.near = dist / 100;
  camera.far = dist * 10;
  camera.updateProjectionMatrix();
  controls.target.copy(sphere.center);
  controls.update();
  needsRender = true;
}

function paint() {
  const col = mesh.geometry.getAttribute('color');
  const arr = col.array;
  const cache = new Map();
  for (let f = 0; f < state.geo.nf; f++) {
    const code = state.faceLabels[f];
    let lin = cache.get(code);
    if (!lin) {
      lin = rgbOf(code).map((x) => srgbLinear(x / 255));
      cache.set(code, lin);
    }
    for (let k = 0; k < 3; k++) arr.set(lin, 9 * f + 3 * k);
  }
  col.needsUpdate = true;
  needsRender = true;
}

// face label from its corners: the label two or three corners share, else the first corner's
function deriveFaceLabels() {
  const { indices, nf } = state.geo;
  const L = state.labels;
  const out = new Int32Array(nf);
  for (let f = 0; f < nf; f++) {
    const a = L[indices[3 * f]], b = L[indices[3 * f + 1]], c = L[indices[3 * f + 2]];
    out[f] = a === b || a === c ? a : b === c ? b : a;
  }
  state.faceLabels = out;
}

// ---------------------------------------------------------------- table and legend

function teethNow() {
  const area = new Map();
  const count = new Map();
  for (let f = 0; f < state.geo.nf; f++) {
    const code = state.faceLabels[f];
    if (code > 0) area.set(code, (area.get(code) || 0) + state.geo.faceArea[f]);
  }
  for (let v = 0; v < state.labels.length; v++) {
    const code = state.labels[v];
    if (code > 0) count.set(code, (count.get(code) || 0) + 1);
  }
  return [...count.keys()].sort((x, y) => x - y).map((fdi) => ({
    fdi, area: area.get(fdi) || 0, vertices: count.get(fdi),
    confidence: state.confidence.get(fdi), source: state.source.get(fdi) || 'automatic',
  }));
}

function renderTables() {
  const teeth = teethNow();
  const table = $('teeth');
  const body = table.querySelector('tbody');
  body.textContent = '';
  table.classList.toggle('noconf', ![...state.confidence.values()].some((x) => x !== undefined));
  for (const t of teeth) {
    const tr = document.createElement('tr');
    tr.dataset.fdi = String(t.fdi);
    const input = document.createElement('input');
    input.type = 'number';
    input.className = 'fdi';
    input.value = String(t.fdi);
    input.min = '11';
    input.max = '48';
    input.title = 'Type the correct number and press Enter';
    input.addEventListener('change', () => relabel(t.fdi, Number(input.value)));
    const cells = [
      input, swatch(t.fdi), t.area.toFixed(1), String(t.vertices),
      t.confidence === undefined ? '' : Number(t.confidence).toFixed(2), t.source,
    ];
    cells.forEach((c, i) => {
      const td = document.createElement('td');
      if (c instanceof Node) td.append(c); else td.textContent = c;
      if (i === 1) td.className = 'sw';
      if (i === 4) td.className = 'conf';
      if (i === 5) td.className = 'source';
      tr.append(td);
    });
    body.append(tr);
  }
  const legend = $('legend');
  legend.textContent = '';
  for (const code of [0, ...teeth.map((t) => t.fdi)]) {
    const li = document.createElement('li');
    li.dataset.fdi = String(code);
    li.append(swatch(code), ` ${code === 0 ? 'gum' : code}`);
    legend.append(li);
  }
  state.teeth = teeth;
}

function swatch(code) {
  const s = document.createElement('span');
  s.style.background = css(rgbOf(code));
  return s;
}

function validFdi(code) {
  const jaw = state.result?.jaw;
  const q = Math.floor(code / 10), p = code % 10;
  if (!(q >= 1 && q <= 4 && p >= 1 && p <= 8)) return false;
  if (jaw === 'lower') return q >= 3;
  if (jaw === 'upper') return q <= 2;
  return true;
}

function relabel(from, to) {
  if (from === to) return;
  if (!validFdi(to)) {
    $('editinfo').textContent = `${to} is not a tooth of the ${state.result?.jaw || ''} jaw; nothing changed.`;
    renderTables();
    return;
  }
  const L = state.labels;
  const swap = L.includes(to);
  for (let v = 0; v < L.length; v++) {
    if (L[v] === from) L[v] = to;
    else if (swap && L[v] === to) L[v] = from;
  }
  for (let f = 0; f < state.faceLabels.length; f++) {
    const c = state.faceLabels[f];
    if (c === from) state.faceLabels[f] = to;
    else if (swap && c === to) state.faceLabels[f] = from;
  }
  const cf = state.confidence.get(from), ct = state.confidence.get(to);
  state.confidence.set(to, cf);
  if (swap) state.confidence.set(from, ct); else state.confidence.delete(from);
  state.source.set(to, 'corrected');
  if (swap) state.source.set(from, 'corrected');
  state.dirty = true;
  $('editinfo').textContent = swap ? `Swapped ${from} and ${to}. Save to keep it.` : `Tooth ${from} is now ${to}. Save to keep it.`;
  paint();
  renderTables();
}

// ---------------------------------------------------------------- jobs

async function submit(file) {
  state.file = file;
  state.ready = false;
  const form = new FormData();
  form.append('file', file, file.name);
  form.append('jaw', $('jaw').value);
  form.append('formats', 'json,glb');
  setPhase('uploading', `Uploading ${file.name} (${(file.size / 1e6).toFixed(1)} MB)…`);
  try {
    const job = await (await api('/v1/jobs', { method: 'POST', body: form })).json();
    history.replaceState(null, '', `/viewer?job=${encodeURIComponent(job.id)}`);
    // the state the job was created in (queued), shown before the first poll: a small scan
    // may be done by then, and the user still sees that it went through the queue
    if (job.state === 'queued' || job.state === 'running') setPhase(job.state, `${job.state} · 0%`);
    await follow(job.id);
  } catch (err) {
    setPhase('error', explain(err));
  }
}

async function follow(jobId) {
  state.jobId = jobId;
  state.meshJob = null;
  state.meshId = null;
  for (;;) {
    const job = await (await api(`/v1/jobs/${encodeURIComponent(jobId)}`)).json();
    state.job = job;
    $('progress').value = job.state === 'succeeded' ? 1 : Number(job.progress || 0);
    $('jobinfo').textContent = `Job ${job.id}: ${job.state}`;
    if (job.state === 'succeeded') break;
    if (job.state === 'failed' || job.state === 'canceled') {
      setPhase('error', `The job ${job.state}: ${job.error?.detail || job.error?.title || ''}`);
      return;
    }
    const pct = Math.round(100 * Number(job.progress || 0));
    setPhase(job.state, `${job.state}${job.stage ? ` · ${job.stage}` : ''} · ${pct}%`);
    await sleep(POLL_MS);
  }
  await loadResult(jobId);
}

async function loadResult(jobId) {
  setPhase('loading', 'Downloading the result…');
  const base = `/v1/jobs/${encodeURIComponent(jobId)}/result`;
  const [jr, gr] = await Promise.all([api(`${base}?format=json`), api(`${base}?format=glb`)]);
  const [jsonBlob, glbBuf] = await Promise.all([jr.blob(), gr.arrayBuffer()]);
  const result = JSON.parse(await jsonBlob.text());
  const glb = parseGlb(glbBuf);
  if (glb.positions.length / 3 !== result.labels.length) {
    throw new Error(`the GLB has ${glb.positions.length / 3} vertices, the JSON ${result.labels.length} labels`);
  }
  state.result = result;
  state.glb = glbBuf;
  buildMesh(glb);
  state.labels = Int32Array.from(result.labels);
  state.faceLabels = result.face_labels && result.face_labels.length === state.geo.nf
    ? Int32Array.from(result.face_labels) : (deriveFaceLabels(), state.faceLabels);
  state.source = new Map();
  state.confidence = new Map((result.teeth || []).map((t) => [t.fdi, t.confidence]));
  clearCut();
  paint();
  renderTables();
  const name = result.id_patient || jobId;
  link('dl-json', jsonBlob, `${name}.labels.json`);
  link('dl-glb', new Blob([glbBuf], { type: 'model/gltf-binary' }), `${name}.glb`);
  $('dl-labels').classList.add('disabled');
  $('cut').disabled = false;
  $('save').disabled = false;
  const teeth = (result.teeth || []).length;
  $('jobinfo').textContent = `Job ${jobId}: ${result.jaw} jaw, ${teeth} teeth, ${result.n_vertices} vertices, ${result.n_faces} faces.`;
  state.ready = true;
  setPhase('ready', `${name}: ${teeth} teeth. Drag to turn, scroll to zoom, hover for a tooth's number.`);
}

function link(id, blob, filename) {
  const a = $(id);
  if (a.href && a.href.startsWith('blob:')) URL.revokeObjectURL(a.href);
  a.href = URL.createObjectURL(blob);
  a.download = filename;
  a.classList.remove('disabled');
}

// ---------------------------------------------------------------- interactive partition

function ensureMeshJob() {
  if (!state.meshJob) {
    state.meshJob = (async () => {
      const form = new FormData();
      const name = state.result.id_patient || state.jobId;
      // the scan itself when this page opened it, else the job's GLB: same vertices, same order
      if (state.file) form.append('file', state.file, state.file.name);
      else form.append('file', new Blob([state.glb], { type: 'model/gltf-binary' }), `${name}.glb`);
      if (state.result.jaw === 'upper' || state.result.jaw === 'lower') form.append('jaw', state.result.jaw);
      $('editinfo').textContent = 'Preparing the scan for clicks…';
      const job = await (await api('/v1/meshes', { method: 'POST', body: form })).json();
      for (;;) {
        const doc = await (await api(`/v1/meshes/${encodeURIComponent(job.id)}`)).json();
        if (doc.state === 'succeeded') break;
        if (doc.state === 'failed' || doc.state === 'canceled') {
          throw new Error(`preparing the clicks ${doc.state}: ${doc.error?.detail || ''}`);
        }
        await sleep(POLL_MS);
      }
      state.meshId = job.id;
      $('editinfo').textContent = 'Ready: click at the two gaps either side of a tooth.';
      return job.id;
    })();
    state.meshJob.catch((err) => {
      state.meshJob = null;
      $('editinfo').textContent = explain(err);
    });
  }
  return state.meshJob;
}

function clearCut() {
  state.clicks = [];
  overlay.clear();
  needsRender = true;
}

function toggleCut() {
  state.cutting = !state.cutting;
  $('cut').classList.toggle('on', state.cutting);
  canvas.style.cursor = state.cutting ? 'crosshair' : '';
  if (state.cutting) ensureMeshJob();
  else clearCut();
}

function marker(point) {
  const r = Math.max(0.25, mesh.geometry.boundingSphere.radius / 150);
  const m = new THREE.Mesh(new THREE.SphereGeometry(r, 16, 12), new THREE.MeshBasicMaterial({ color: 0x111111 }));
  m.position.copy(point);
  overlay.add(m);
  needsRender = true;
}

async function onPick(point) {
  if (state.clicks.length >= 2) clearCut();
  state.clicks.push([point.x, point.y, point.z]);
  marker(point);
  if (state.clicks.length < 2) {
    $('editinfo').textContent = 'Now click at the gap on the other side of the tooth.';
    return;
  }
  const points = state.clicks;
  $('editinfo').textContent = 'Cutting…';
  try {
    const meshId = await ensureMeshJob();
    const r = await api(`/v1/meshes/${encodeURIComponent(meshId)}/partitions`, {
      method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ points }),
    });
    applyPartition(await r.json());
  } catch (err) {
    $('editinfo').textContent = `No tooth: ${explain(err)}`;
    clearCut();
  }
}

function applyPartition(doc) {
  state.lastPartition = doc;
  const L = state.labels;
  let fdi = doc.fdi;
  if (!validFdi(fdi)) {
    const votes = new Map();
    for (const v of doc.vertices) if (L[v] > 0) votes.set(L[v], (votes.get(L[v]) || 0) + 1);
    fdi = [...votes.entries()].sort((x, y) => y[1] - x[1])[0]?.[0];
    if (!validFdi(fdi)) {
      const codes = Object.keys(state.legend.colors).map(Number).filter((c) => c > 0 && validFdi(c));
      fdi = codes.find((c) => !L.includes(c)) ?? codes[0];
    }
  }
  for (let v = 0; v < L.length; v++) if (L[v] === fdi) L[v] = 0; // the cut replaces that tooth
  for (const v of doc.vertices) L[v] = fdi;
  deriveFaceLabels();
  state.source.set(fdi, 'interactive');
  state.confidence.delete(fdi);
  state.dirty = true;
  const loop = doc.boundary.map((p) => new THREE.Vector3(p[0], p[1], p[2]));
  if (loop.length > 1) {
    const line = new THREE.LineLoop(new THREE.BufferGeometry().setFromPoints(loop), new THREE.LineBasicMaterial({ color: 0x000000 }));
    overlay.add(line);
  }
  paint();
  renderTables();
  $('editinfo').textContent = `Cut tooth ${fdi} (${doc.vertices.length} vertices, ${Math.round(doc.elapsed_ms)} ms). Correct its number in the table if needed, then save.`;
}

async function save() {
  $('save').disabled = true;
  try {
    const meshId = await ensureMeshJob();
    const byTooth = new Map();
    state.labels.forEach((code, v) => {
      if (code > 0) {
        if (!byTooth.has(code)) byTooth.set(code, []);
        byTooth.get(code).push(v);
      }
    });
    const teeth = [...byTooth.entries()].map(([fdi, vertices]) => ({ fdi, vertices }));
    const r = await api(`/v1/meshes/${encodeURIComponent(meshId)}/labels`, {
      method: 'PUT', headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify({ teeth, keep_automatic: false }),
    });
    const summary = await r.json();
    state.saved = summary;
    state.dirty = false;
    const lr = await api(`/v1/meshes/${encodeURIComponent(meshId)}/labels`);
    link('dl-labels', await lr.blob(), `${state.result.id_patient || state.jobId}.corrected.labels.json`);
    // "Saved" only once the corrected labels can be downloaded too
    $('editinfo').textContent = `Saved ${summary.n_teeth} teeth (sha256 ${summary.sha256.slice(0, 12)}…).`;
  } catch (err) {
    $('editinfo').textContent = `Not saved: ${explain(err)}`;
  } finally {
    $('save').disabled = false;
  }
}

// ---------------------------------------------------------------- pointer: hover and clicks

const raycaster = new THREE.Raycaster();
function hit(clientX, clientY) {
  if (!mesh) return null;
  const rect = canvas.getBoundingClientRect();
  const ndc = new THREE.Vector2(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
  raycaster.setFromCamera(ndc, camera);
  return raycaster.intersectObject(mesh, false)[0] || null;
}

let hoverPending = null;
canvas.addEventListener('pointermove', (ev) => {
  if (hoverPending) { hoverPending = ev; return; }
  hoverPending = ev;
  requestAnimationFrame(() => {
    const e = hoverPending;
    hoverPending = null;
    const h = hit(e.clientX, e.clientY);
    const tip = $('hover');
    if (!h || !state.faceLabels) { tip.hidden = true; delete tip.dataset.fdi; return; }
    const code = state.faceLabels[h.faceIndex];
    tip.dataset.fdi = String(code);
    tip.textContent = code === 0 ? 'gum' : `tooth ${code}`;
    const rect = canvas.getBoundingClientRect();
    tip.style.left = `${e.clientX - rect.left + 14}px`;
    tip.style.top = `${e.clientY - rect.top + 10}px`;
    tip.hidden = false;
    for (const tr of $('teeth').querySelectorAll('tr.active')) tr.classList.remove('active');
    $('teeth').querySelector(`tr[data-fdi="${code}"]`)?.classList.add('active');
  });
});
canvas.addEventListener('pointerleave', () => { $('hover').hidden = true; });

let down = null;
canvas.addEventListener('pointerdown', (ev) => { down = { x: ev.clientX, y: ev.clientY, t: performance.now() }; });
canvas.addEventListener('pointerup', (ev) => {
  if (!down || !state.cutting) return;
  const moved = Math.hypot(ev.clientX - down.x, ev.clientY - down.y);
  down = null;
  if (moved > 5) return; // a drag turns the view
  const h = hit(ev.clientX, ev.clientY);
  if (h) onPick(h.point);
});

// ---------------------------------------------------------------- file picker, drag and drop

$('file').addEventListener('change', () => {
  const f = $('file').files[0];
  if (f) submit(f);
});
const drop = $('drop');
document.addEventListener('dragover', (ev) => { ev.preventDefault(); drop.hidden = false; });
document.addEventListener('dragleave', (ev) => { if (!ev.relatedTarget) drop.hidden = true; });
document.addEventListener('drop', (ev) => {
  ev.preventDefault();
  drop.hidden = true;
  const f = ev.dataTransfer?.files?.[0];
  if (f) submit(f);
});
$('cut').addEventListener('click', toggleCut);
$('save').addEventListener('click', save);
$('apikey').value = sessionStorage.getItem(KEY_STORE) || '';
$('apikey').addEventListener('change', () => {
  sessionStorage.setItem(KEY_STORE, $('apikey').value.trim());
  if (!state.ready && state.jobId && document.body.dataset.phase === 'error') openJob(state.jobId);
});

async function openJob(jobId) {
  try {
    await follow(jobId);
  } catch (err) {
    setPhase('error', explain(err));
  }
}

// for tests and scripts: the state, and where a model-space point is on the screen
window.toothsegViewer = {
  state,
  project(p) {
    const v = new THREE.Vector3(p[0], p[1], p[2]).project(camera);
    const rect = canvas.getBoundingClientRect();
    return { x: rect.left + (v.x + 1) / 2 * rect.width, y: rect.top + (1 - v.y) / 2 * rect.height };
  },
};

async function main() {
  try {
    state.legend = await (await fetch('/viewer/legend.json')).json();
  } catch (err) {
    setPhase('error', `No legend: ${err}`);
    return;
  }
  requestAnimationFrame(loop);
  const jobId = new URLSearchParams(location.search).get('job');
  if (jobId) {
    state.jobId = jobId;
    await openJob(jobId);
  }
}
main();
