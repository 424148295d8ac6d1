// What every viewer page shares: the API (with the session's key), the page's config, small DOM
// helpers, a .npy reader, colour maps, and the shape space read from a job's basis.glb.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { MeshoptDecoder } from 'three/addons/libs/meshopt_decoder.module.js';

export const config = JSON.parse(document.getElementById('qshape-config').textContent || '{}');

export class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

/** fetch() on this origin with the session cookie; JSON (or the raw response with raw: true). */
export async function api(path, { method = 'GET', headers = {}, raw = false } = {}) {
  const response = await fetch(path, { method, headers, credentials: 'same-origin' });
  if (!response.ok) {
    let detail = `${response.status} ${response.statusText}`;
    try { detail = (await response.json()).detail || detail; } catch (_) { /* not JSON */ }
    throw new ApiError(response.status, detail);
  }
  if (raw) return response;
  return response.status === 204 ? null : response.json();
}

/** An element: el('a', {href: '/'}, 'text', child, ...). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key === 'class') node.className = value;
    else if (key.startsWith('on')) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? '' : value);
  }
  for (const child of children.flat()) {
    if (child !== undefined && child !== null) node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

export function main() { return document.getElementById('main'); }

export function showError(err) {
  main().replaceChildren(el('p', { class: 'error' }, String(err && err.message ? err.message : err)));
  console.warn(err); // eslint-disable-line no-console
}

/** Who the session is; null (and a key form in the page) when the server wants a key. */
export async function session() {
  try {
    const who = await api('/v1/session');
    const who_ = document.getElementById('who');
    who_.replaceChildren(`tenant ${who.tenant}`);
    if (who.key_id) {
      who_.append(el('button', { onclick: async () => { await api('/v1/session', { method: 'DELETE' }); location.assign('/'); } }, 'Sign out'));
    }
    return who;
  } catch (err) {
    if (err.status !== 401) throw err;
    keyForm();
    return null;
  }
}

function keyForm() {
  const input = el('input', { type: 'password', name: 'key', placeholder: 'qsk_…', autocomplete: 'off', required: true });
  const message = el('p', { class: 'error' });
  const form = el('form', { class: 'key panel' },
    el('h1', {}, 'Sign in'),
    el('p', { class: 'lead' }, 'This server needs an API key (from ', el('code', {}, 'qshape keys create'),
      '). It is kept for this browser session in an HttpOnly cookie, never in a URL.'),
    el('label', {}, 'API key ', input), ' ', el('button', { class: 'primary', type: 'submit' }, 'Sign in'), message);
  form.addEventListener('submit', async (event) => {
    event.preventDefault();
    try {
      await api('/v1/session', { method: 'POST', headers: { Authorization: `Bearer ${input.value.trim()}` } });
      location.assign(config.next || location.pathname + location.search);
    } catch (err) {
      message.textContent = err.message;
    }
  });
  main().replaceChildren(form);
}

export function fmt(x, digits = 3) {
  if (x === null || x === undefined || Number.isNaN(x)) return '–';
  if (x === 0) return '0';
  const a = Math.abs(x);
  return a >= 1e4 || a < 1e-3 ? x.toExponential(digits - 1) : x.toPrecision(digits);
}

export function bytes(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1024 * 1024) return `${(n / 1024).toFixed(1)} KiB`;
  return `${(n / 1024 / 1024).toFixed(2)} MiB`;
}

/** A .npy file (little-endian float32/float64, C order) as {shape, data: Float64Array}. */
export function parseNpy(buffer) {
  const bytes_ = new Uint8Array(buffer);
  const major = bytes_[6];
  const view = new DataView(buffer);
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder().decode(bytes_.subarray(start, start + headerLength));
  const descr = /'descr':\s*'([^']+)'/.exec(header)[1];
  if (/'fortran_order':\s*True/.test(header)) throw new Error('a Fortran-ordered .npy');
  const shape = /'shape':\s*\(([^)]*)\)/.exec(header)[1].split(',').map((s) => s.trim()).filter(Boolean).map(Number);
  const offset = start + headerLength;
  const count = shape.reduce((a, b) => a * b, 1);
  let data;
  if (descr === '<f4') data = Float64Array.from(new Float32Array(buffer.slice(offset, offset + 4 * count)));
  else if (descr === '<f8') data = new Float64Array(buffer.slice(offset, offset + 8 * count));
  else throw new Error(`unsupported .npy dtype ${descr}`);
  return { shape, data };
}

/** The dataset's frames as the API stores them (GET /v1/datasets/{id}/frames). */
export async function loadFrames(datasetId) {
  const response = await api(`/v1/datasets/${datasetId}/frames`, { raw: true });
  const f = Number(response.headers.get('X-QShape-Frames'));
  const n = Number(response.headers.get('X-QShape-Vertices'));
  const m = Number(response.headers.get('X-QShape-Faces'));
  const buffer = await response.arrayBuffer();
  return { f, n, m, vertices: new Float32Array(buffer, 0, f * n * 3), faces: new Uint32Array(buffer, f * n * 12, m * 3) };
}

// ------------------------------------------------------------------ colours

const HEAT = [[0.988, 0.998, 0.645], [0.988, 0.651, 0.212], [0.882, 0.392, 0.384], [0.694, 0.165, 0.565],
  [0.416, 0.0, 0.659], [0.051, 0.031, 0.529]]; // plasma, light (0) to dark (1)
const SEQUENTIAL = [[0.969, 0.984, 1.0], [0.62, 0.792, 0.882], [0.259, 0.573, 0.776], [0.031, 0.318, 0.612],
  [0.031, 0.188, 0.42]];

function ramp(stops, t) {
  const x = Math.min(1, Math.max(0, t)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(x));
  const u = x - i;
  return stops[i].map((a, c) => a + u * (stops[i + 1][c] - a));
}

/** Vertex colours (Float32Array 3n) of values scaled by ``top``: 'heat' (errors) or 'sequential' (magnitudes). */
export function colours(values, top, map = 'heat') {
  const stops = map === 'heat' ? HEAT : SEQUENTIAL;
  const out = new Float32Array(values.length * 3);
  for (let i = 0; i < values.length; i += 1) {
    const c = ramp(stops, top > 0 ? values[i] / top : 0);
    out[3 * i] = c[0]; out[3 * i + 1] = c[1]; out[3 * i + 2] = c[2];
  }
  return out;
}

export function legend(label, top, map = 'heat') {
  return el('div', { class: 'legend' }, el('div', {}, label), el('div', { class: `bar ${map === 'heat' ? '' : 'sequential'}` }),
    el('div', { class: 'ends' }, el('span', {}, '0'), el('span', {}, fmt(top))));
}

// ------------------------------------------------------------------ the shape space of basis.glb

/**
 * A job's shape space as its basis.glb holds it (DESIGN.md, "glTF output"): the base POSITION,
 * one morph target per real component or four per quaternion component (cK.w, cK.x, cK.y, cK.z),
 * the training animation (the morph weights of every frame, relative to ``base.weights``) and the
 * root node's translation per frame (the centroids).  Positions are computed here on the CPU,
 * exactly as a glTF renderer's morphing does: base + sum_j influence_j target_j, then the nodes'
 * transforms.
 */
export class BasisModel {
  static async load(url) {
    const loader = new GLTFLoader().setMeshoptDecoder(MeshoptDecoder);
    const gltf = await loader.loadAsync(url);
    return new BasisModel(gltf);
  }

  constructor(gltf) {
    this.gltf = gltf;
    let mesh = null;
    gltf.scene.traverse((o) => { if (!mesh && o.isMesh && o.geometry.morphAttributes.position) mesh = o; });
    if (!mesh) throw new Error('basis.glb has no mesh with morph targets');
    this.mesh = mesh;
    const json = gltf.parser.json;
    const meshJson = json.meshes.find((m) => m.extras && m.extras.qshape) || json.meshes[0];
    this.extras = meshJson.extras.qshape;
    this.names = meshJson.extras.targetNames;
    const g = mesh.geometry;
    this.n = g.attributes.position.count;
    this.base = plain(g.attributes.position);
    this.targets = g.morphAttributes.position.map(plain);
    this.M = this.targets.length;
    this.index = g.index ? Uint32Array.from(g.index.array) : null;
    this.quaternion = Boolean(this.extras.quaternion);
    this.K = this.extras.n_components;
    this.component = this.names.map((name) => Number(/^c(\d+)/.exec(name)[1]));
    this.dim = this.names.map((name) => ({ w: 0, x: 1, y: 2, z: 3 })[name.split('.')[1]] ?? 0);
    this.baseWeights = Float64Array.from(this.extras.base && this.extras.base.weights ? this.extras.base.weights : new Array(this.M).fill(0));
    this.sparse = this.extras.base && this.extras.base.kind === 'rest_shape';
    // the training animation: morph weights (f x M) and the root's translation (f x 3)
    const clip = gltf.animations[0];
    const morph = clip.tracks.find((t) => t.name.endsWith('.morphTargetInfluences'));
    const move = clip.tracks.find((t) => t.name.endsWith('.position'));
    this.f = morph.times.length;
    this.anim = Float64Array.from(morph.values);
    this.translations = move ? Float64Array.from(move.values) : null;
    this.root = move ? gltf.scene.getObjectByName(THREE.PropertyBinding.parseTrackName(move.name).nodeName) : null;
    // the statistics of the training weights: mean and standard deviation (over frames) of each target's weight
    this.mean = new Float64Array(this.M);
    this.sigma = new Float64Array(this.M);
    for (let j = 0; j < this.M; j += 1) {
      let s = 0; let s2 = 0;
      for (let t = 0; t < this.f; t += 1) { const w = this.anim[t * this.M + j]; s += w; s2 += w * w; }
      this.mean[j] = s / this.f;
      this.sigma[j] = Math.sqrt(Math.max(0, s2 / this.f - this.mean[j] * this.mean[j]));
    }
    this.meanTranslation = [0, 0, 0];
    if (this.translations) {
      for (let t = 0; t < this.f; t += 1) for (let c = 0; c < 3; c += 1) this.meanTranslation[c] += this.translations[3 * t + c] / this.f;
    }
  }

  /** The morph weights of training frame ``t`` with only the first ``k`` components (the others' absolute weights 0). */
  frameInfluences(t, k = this.K) {
    const w = new Float64Array(this.M);
    for (let j = 0; j < this.M; j += 1) w[j] = this.component[j] < k ? this.anim[t * this.M + j] : -this.baseWeights[j];
    return w;
  }

  frameTranslation(t) {
    return this.translations ? [0, 1, 2].map((c) => this.translations[3 * t + c]) : [0, 0, 0];
  }

  /** The mean shape (sparse methods: the rest shape, all weights 0) moved along component ``k``:
   * ``steps`` holds the multiples of sigma per dimension (w, x, y, z; one for a real component). */
  componentInfluences(k, steps) {
    const w = this.sparse ? new Float64Array(this.M) : Float64Array.from(this.mean);
    for (let j = 0; j < this.M; j += 1) if (this.component[j] === k) w[j] += (steps[this.dim[j]] || 0) * this.sigma[j];
    return w;
  }

  /** World positions (Float32Array 3n) for morph weights ``w`` and the root translated by ``translation``. */
  positions(w, translation = [0, 0, 0]) {
    const p = Float64Array.from(this.base);
    for (let j = 0; j < this.M; j += 1) {
      const a = w[j];
      if (a === 0) continue;
      const d = this.targets[j];
      for (let i = 0; i < p.length; i += 1) p[i] += a * d[i];
    }
    if (this.root) this.root.position.set(translation[0], translation[1], translation[2]);
    this.gltf.scene.updateMatrixWorld(true);
    const e = this.mesh.matrixWorld.elements;
    const out = new Float32Array(p.length);
    for (let i = 0; i < p.length; i += 3) {
      const x = p[i]; const y = p[i + 1]; const z = p[i + 2];
      out[i] = e[0] * x + e[4] * y + e[8] * z + e[12];
      out[i + 1] = e[1] * x + e[5] * y + e[9] * z + e[13];
      out[i + 2] = e[2] * x + e[6] * y + e[10] * z + e[14];
    }
    return out;
  }

  /** |u_k| per vertex: the magnitude of component ``k`` (for a quaternion one, over its four targets: sum |target|^2 = 3 |u|^2). */
  magnitude(k) {
    const out = new Float64Array(this.n);
    let parts = 0;
    for (let j = 0; j < this.M; j += 1) {
      if (this.component[j] !== k) continue;
      parts += 1;
      const d = this.targets[j];
      for (let i = 0; i < this.n; i += 1) out[i] += d[3 * i] ** 2 + d[3 * i + 1] ** 2 + d[3 * i + 2] ** 2;
    }
    const scale = parts === 4 ? 3 : 1;
    for (let i = 0; i < this.n; i += 1) out[i] = Math.sqrt(out[i] / scale);
    return out;
  }
}

function plain(attribute) {
  const out = new Float64Array(attribute.count * 3);
  for (let i = 0; i < attribute.count; i += 1) {
    out[3 * i] = attribute.getX(i); out[3 * i + 1] = attribute.getY(i); out[3 * i + 2] = attribute.getZ(i);
  }
  return out;
}

/** Per-vertex distance between two position arrays (3n) and their RMS. */
export function vertexErrors(a, b) {
  const n = a.length / 3;
  const e = new Float64Array(n);
  let s = 0;
  for (let i = 0; i < n; i += 1) {
    const dx = a[3 * i] - b[3 * i]; const dy = a[3 * i + 1] - b[3 * i + 1]; const dz = a[3 * i + 2] - b[3 * i + 2];
    const d2 = dx * dx + dy * dy + dz * dz;
    e[i] = Math.sqrt(d2); s += d2;
  }
  return { errors: e, rms: Math.sqrt(s / n) };
}

/** The diagonal of the bounding box of the frames (f x n x 3). */
export function diagonal(vertices) {
  const lo = [Infinity, Infinity, Infinity]; const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < vertices.length; i += 3) {
    for (let c = 0; c < 3; c += 1) { lo[c] = Math.min(lo[c], vertices[i + c]); hi[c] = Math.max(hi[c], vertices[i + c]); }
  }
  return Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
}
