// GET /v1/jobs/{id}/view: one job's shape space.
//
// "Animation": the original frame (left) beside its reconstruction from basis.glb with the first
// K components (right), coloured by the error per vertex; the frame's E_RMS.  "Components": the
// mean shape moved along component k by s standard deviations of the training weights (section
// 6.2.2; for a quaternion component along each of the four parts w, x, y, z of its weight), or for
// a sparse method the component's magnitude per vertex on the rest shape, with its centre.  Below,
// the job's curves from result.json.
//
// A quaternion job can also be drawn from basis.quaternion.glb by the project's own decoder
// (clients/three/quaternion-basis.js: the quaternion product in the vertex shader); the error
// colours need the positions on the CPU, so they are shown with basis.glb only.
//
// window.qshapeView is the page's interface for tests and the console: positions(view), setFrame,
// setK, setTab, setComponent, setSteps, setDecoder, erms(), plots().
import {
  BasisModel, api, colours, config, diagonal, el, fmt, legend, loadFrames, main, session, showError, vertexErrors,
} from './common.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { MeshoptDecoder } from 'three/addons/libs/meshopt_decoder.module.js';
import { QuaternionBasis } from '/static/vendor/qshape/quaternion-basis.js';
import { linePlot } from './plots.js';
import { Stage, ShapeMesh } from './scene.js';

const DIMS = ['w', 'x', 'y', 'z'];

async function run() {
  const who = await session();
  if (!who) return;
  const job = await api(`/v1/jobs/${config.job}`);
  const dataset = await api(`/v1/datasets/${job.dataset_id}`).catch(() => ({ filename: job.dataset_id }));
  const name = dataset.filename;
  if (job.state !== 'succeeded') {
    main().replaceChildren(el('h1', {}, `${job.method} of ${name}`),
      el('p', { class: `state-${job.state}` }, `This job is ${job.state}.`, job.error ? ` ${job.error}` : ''),
      job.state === 'queued' || job.state === 'running' ? el('p', { class: 'muted' }, 'The page reloads when it ends.') : null);
    if (job.state === 'queued' || job.state === 'running') setTimeout(() => location.reload(), 2000);
    window.qshapeReady = true;
    return;
  }
  const [result, model, frames] = await Promise.all([
    api(`/v1/jobs/${job.id}/artifacts/result.json`),
    BasisModel.load(`/v1/jobs/${job.id}/artifacts/basis.glb`),
    loadFrames(job.dataset_id),
  ]);
  const view = new JobView(job, name, result, model, frames);
  window.qshapeView = view;
  window.qshapeReady = true;
}

class JobView {
  constructor(job, name, result, model, frames) {
    Object.assign(this, { job, name, result, model, frames });
    this.diag = diagonal(frames.vertices);
    this.state = { tab: 'animation', t: 0, K: model.K, k: 0, steps: [0, 0, 0, 0], playing: false, decoder: 'cpu' };
    this.gpu = null; // {gltf, qb, mean, sigma} once basis.quaternion.glb is loaded
    this.build();
    this.stage.frame(this.original(0));
    this.update();
  }

  original(t) {
    const n3 = this.model.n * 3;
    return this.frames.vertices.subarray(t * n3, (t + 1) * n3);
  }

  build() {
    const { job, name, model, result } = this;
    const sparse = model.sparse;
    const canvas = el('canvas', { 'aria-label': 'shapes' });
    this.labels = [el('span', { class: 'label left' }), el('span', { class: 'label right' })];
    this.legendBox = el('div');
    const stage = el('div', { class: 'stage' }, canvas, ...this.labels, this.legendBox);
    this.stats = el('div', { class: 'stat' });
    this.controls = el('div', { class: 'controls panel' });
    const describe = sparse
      ? 'Sparse components (SPLOCS, chapter 5): each one moves a local region of the mesh; frames are the rest shape plus the weighted components.'
      : model.quaternion
        ? 'Quaternion PCA (chapter 6): every vertex is a pure quaternion, so x, y and z move together; each component has a quaternion weight with four parts (w, x, y, z).'
        : 'PCA: each component is a direction of shape change; frames are the weighted sum of the components plus each frame\'s centroid.';
    main().replaceChildren(
      el('h1', {}, `${job.method} of ${name}: ${model.K} components`),
      el('p', { class: 'lead' }, describe, ` ${model.f} frames × ${model.n} vertices. `,
        'Drag to turn the view, scroll to zoom. ', el('a', { href: '/' }, 'All jobs')),
      el('div', { class: 'viewer' }, stage, this.controls),
      el('h2', {}, 'Curves'),
      this.plotsBox = el('div', { class: 'plots' }));
    this.stage = new Stage(canvas, 2);
    this.meshes = [new ShapeMesh(model.index, model.n), new ShapeMesh(model.index, model.n)];
    this.stage.add(0, this.meshes[0]);
    this.stage.add(1, this.meshes[1]);
    this.buildControls();
    this.buildPlots(result, name);
  }

  buildControls() {
    const { model } = this;
    const tab = (id, label) => el('button', { 'data-tab': id, onclick: () => this.setTab(id) }, label);
    this.tabs = el('div', { class: 'tabs' }, tab('animation', 'Animation'), tab('components', 'Components'));
    // animation
    this.frameInput = el('input', { type: 'range', min: 0, max: model.f - 1, value: 0, step: 1, 'aria-label': 'frame' });
    this.frameInput.addEventListener('input', () => this.setFrame(Number(this.frameInput.value)));
    this.frameValue = el('span', { class: 'value' });
    this.kInput = el('input', { type: 'range', min: 1, max: model.K, value: model.K, step: 1, 'aria-label': 'components used' });
    this.kInput.addEventListener('input', () => this.setK(Number(this.kInput.value)));
    this.kValue = el('span', { class: 'value' });
    this.play = el('button', { onclick: () => this.toggle() }, 'Play');
    this.animationBox = el('div', {},
      el('div', { class: 'row' }, this.play),
      el('div', { class: 'row' }, el('label', {}, 'Frame ', this.frameValue), this.frameInput),
      el('div', { class: 'row' }, el('label', {}, 'Components used (the first K) ', this.kValue), this.kInput));
    // components
    this.componentSelect = el('select', { 'aria-label': 'component' },
      ...Array.from({ length: model.K }, (_, k) => el('option', { value: k }, `component ${k + 1}`)));
    this.componentSelect.addEventListener('change', () => this.setComponent(Number(this.componentSelect.value)));
    this.stepInputs = [];
    const dims = model.quaternion ? DIMS : [''];
    const rows = dims.map((dim, d) => {
      const input = el('input', { type: 'range', min: -3, max: 3, value: 0, step: 0.1, 'aria-label': `steps along ${dim || 'the component'}` });
      const value = el('span', { class: 'value' });
      input.addEventListener('input', () => { const s = this.state.steps.slice(); s[d] = Number(input.value); this.setSteps(s); });
      this.stepInputs.push({ input, value });
      return el('div', { class: 'row' }, el('label', {}, model.quaternion ? `along ${dim} of the weight ` : 'along the component ', value), input);
    });
    this.componentsBox = el('div', {},
      el('div', { class: 'row' }, this.componentSelect, ' ', el('button', { onclick: () => this.setSteps([0, 0, 0, 0]) }, 'Reset')),
      el('p', { class: 'muted' }, model.sparse
        ? 'Left: the component\'s magnitude |u_k| per vertex on the rest shape; the green dot is its centre (largest magnitude). Right: the rest shape moved by s standard deviations of the training weights.'
        : 'Left: the mean shape. Right: the mean shape moved by s standard deviations σ of the training weights along this component (σ = √(λ/f) of the eigenvalue λ over f frames).'),
      ...rows);
    const parts = [this.tabs, this.animationBox, this.componentsBox, this.stats];
    if (this.result.artifacts && this.result.artifacts['basis.quaternion.glb']) {
      this.decoderSelect = el('select', { 'aria-label': 'decoder' },
        el('option', { value: 'cpu' }, 'basis.glb: morph targets'),
        el('option', { value: 'gpu' }, 'basis.quaternion.glb: quaternion product on the GPU'));
      this.decoderSelect.addEventListener('change', () => this.setDecoder(this.decoderSelect.value));
      parts.splice(1, 0, el('div', { class: 'row' }, el('label', {}, 'Drawn from'), this.decoderSelect));
    }
    this.controls.replaceChildren(...parts);
  }

  buildPlots(result, name) {
    const plots = [];
    const curves = result.error_curves;
    const title = (what) => `${name}: ${what} (${result.method})`;
    if (curves && curves.components) {
      const series = [{ name: 'training frames', x: curves.components, y: curves.train_erms, colour: '#0072b2', marker: 'circle' }];
      if (curves.test_erms) series.push({ name: 'held-out frames', x: curves.components, y: curves.test_erms, colour: '#d55e00', marker: 'square', dash: '5 3' });
      plots.push(linePlot({ title: title('E_RMS against K'), xLabel: 'components K', yLabel: 'E_RMS', series, logY: true, integerX: true }));
    }
    if (result.rate_distortion && result.rate_distortion.length) {
      const rd = result.rate_distortion;
      const kinds = Object.keys(rd[0].bytes);
      const series = kinds.map((kind) => ({ name: kind === 'native' ? 'native float32' : kind.replace('_glb', '.glb').replace('compact.glb', 'basis.compact.glb'),
        x: rd.map((r) => r.bytes[kind]),
        y: rd.map((r) => (r.file_erms && r.file_erms[kind] !== undefined ? r.file_erms[kind] : (r.test_erms ?? r.train_erms))) }));
      plots.push(linePlot({ title: title('E_RMS against bytes'), xLabel: 'bytes', yLabel: 'E_RMS', series, logX: true, logY: true }));
    }
    if (result.history && result.history.length) {
      const h = result.history;
      plots.push(linePlot({ title: title('convergence'), xLabel: 'iteration', yLabel: 'objective', integerX: true, logY: true,
        series: [{ name: 'objective', x: h.map((e) => e.iteration), y: h.map((e) => e.total) },
          { name: 'data term', x: h.map((e) => e.iteration), y: h.map((e) => e.data), dash: '5 3' },
          { name: 'sparsity term', x: h.map((e) => e.iteration), y: h.map((e) => e.sparsity), dash: '2 3' }] }));
    }
    if (result.explained_variance_ratio) {
      let c = 0;
      const cumulative = result.explained_variance_ratio.map((v) => (c += v));
      plots.push(linePlot({ title: title('explained variance'), xLabel: 'components K', yLabel: 'fraction', integerX: true,
        series: [{ name: 'cumulative', x: cumulative.map((_, i) => i + 1), y: cumulative },
          { name: 'per component', x: cumulative.map((_, i) => i + 1), y: result.explained_variance_ratio, dash: '5 3' }] }));
    }
    this.plotsBox.replaceChildren(...plots);
  }

  // ---------------------------------------------------------------- state

  setTab(tab) { this.state.tab = tab; this.update(); }

  /** 'cpu': the reconstruction from basis.glb; 'gpu': from basis.quaternion.glb, decoded in the vertex shader. */
  async setDecoder(decoder) {
    if (decoder === 'gpu' && !this.gpu) {
      const gltf = await new GLTFLoader().setMeshoptDecoder(MeshoptDecoder).loadAsync(`/v1/jobs/${this.job.id}/artifacts/basis.quaternion.glb`);
      const qb = await QuaternionBasis.fromGLTF(gltf);
      const K4 = 4 * qb.componentCount; const f = qb.frameCount;
      const mean = new Float32Array(K4); const sigma = new Float32Array(K4);
      for (let j = 0; j < K4; j += 1) {
        let a = 0; let b = 0;
        for (let t = 0; t < f; t += 1) { const w = qb.frameWeights[t * K4 + j]; a += w; b += w * w; }
        mean[j] = a / f; sigma[j] = Math.sqrt(Math.max(0, b / f - (a / f) ** 2));
      }
      // the file's normals are the base shape's: shade from the decoded surface instead
      gltf.scene.traverse((o) => { if (o.isMesh) { o.material.flatShading = true; o.material.needsUpdate = true; } });
      this.gpu = { gltf, qb, mean, sigma };
      this.stage.scenes[1].add(gltf.scene);
    }
    this.state.decoder = decoder === 'gpu' ? 'gpu' : 'cpu';
    if (this.decoderSelect) this.decoderSelect.value = this.state.decoder;
    this.update();
    return this.state.decoder;
  }

  /** The GPU decoder's weights (4K) and centroid for the current state. */
  gpuWeights() {
    const { qb, mean, sigma } = this.gpu;
    const { state } = this;
    const K4 = 4 * qb.componentCount;
    if (state.tab === 'animation') {
      const w = Float32Array.from(qb.frameWeights.subarray(state.t * K4, (state.t + 1) * K4));
      w.fill(0, 4 * state.K);
      return { w, c: qb.translations ? Array.from(qb.translations.subarray(3 * state.t, 3 * state.t + 3)) : null };
    }
    const w = Float32Array.from(mean);
    for (let d = 0; d < 4; d += 1) w[4 * state.k + d] += state.steps[d] * sigma[4 * state.k + d];
    return { w, c: this.model.meanTranslation };
  }

  setFrame(t) { this.state.t = Math.max(0, Math.min(this.model.f - 1, Math.round(t))); this.update(); }

  setK(K) { this.state.K = Math.max(1, Math.min(this.model.K, Math.round(K))); this.update(); }

  setComponent(k) { this.state.k = Math.max(0, Math.min(this.model.K - 1, Math.round(k))); this.update(); }

  setSteps(steps) { this.state.steps = [0, 1, 2, 3].map((d) => Math.max(-3, Math.min(3, Number(steps[d] || 0)))); this.update(); }

  toggle() {
    this.state.playing = !this.state.playing;
    this.play.textContent = this.state.playing ? 'Pause' : 'Play';
    const fps = (this.model.extras.animation && this.model.extras.animation.fps) || 24;
    const step = () => {
      if (!this.state.playing) return;
      this.setFrame((this.state.t + 1) % this.model.f);
      setTimeout(() => requestAnimationFrame(step), 1000 / fps);
    };
    if (this.state.playing) this.setTab('animation'), step();
  }

  /** The positions view ``v`` (0 left, 1 right) draws now, as a plain array. */
  positions(v) { return Array.from(this.meshes[v].positions()); }

  /** The plots on the page: their titles and the names of the series each one draws. */
  plots() {
    return [...document.querySelectorAll('.plot')].map((plot) => ({ title: plot.dataset.title,
      series: [...plot.querySelectorAll('path.series')].map((path) => path.dataset.name) }));
  }

  erms() { return this.current; }

  update() {
    const { model, state } = this;
    for (const b of this.tabs.children) b.classList.toggle('active', b.dataset.tab === state.tab);
    this.animationBox.hidden = state.tab !== 'animation';
    this.componentsBox.hidden = state.tab !== 'components';
    this.frameInput.value = state.t; this.frameValue.textContent = `${state.t + 1} of ${model.f}`;
    this.kInput.value = state.K; this.kValue.textContent = `K = ${state.K} of ${model.K}`;
    this.componentSelect.value = state.k;
    this.stepInputs.forEach(({ input, value }, d) => { input.value = state.steps[d]; value.textContent = `s = ${state.steps[d].toFixed(1)} σ`; });
    if (state.tab === 'animation') this.showFrame(); else this.showComponent();
    const gpu = state.decoder === 'gpu' && this.gpu;
    this.meshes[1].object.visible = !gpu;
    if (this.gpu) this.gpu.gltf.scene.visible = Boolean(gpu);
    if (gpu) {
      const { w, c } = this.gpuWeights();
      this.gpu.qb.setWeights(w);
      if (c && this.gpu.qb.root) this.gpu.qb.root.position.set(c[0], c[1], c[2]);
      this.labels[1].textContent += ' (basis.quaternion.glb, decoded on the GPU)';
      this.legendBox.replaceChildren();
    }
    this.stage.render();
  }

  showFrame() {
    const { model, state } = this;
    const orig = this.original(state.t);
    const recon = model.positions(model.frameInfluences(state.t, state.K), model.frameTranslation(state.t));
    const { errors, rms } = vertexErrors(orig, recon);
    const top = Math.max(...errors) || 1e-12;
    this.meshes[0].set(orig);
    this.meshes[0].mark(null);
    this.meshes[1].set(recon, colours(errors, top, 'heat'));
    this.meshes[1].mark(null);
    this.labels[0].textContent = `original frame ${state.t + 1}`;
    this.labels[1].textContent = `reconstructed with ${state.K} of ${model.K} components`;
    this.legendBox.replaceChildren(legend('error per vertex (input units)', top, 'heat'));
    this.current = { frame: state.t, K: state.K, erms: rms, relative: rms / this.diag };
    this.stats.replaceChildren(el('p', {}, el('strong', {}, 'E_RMS of this frame: '), fmt(rms, 4),
      ` (${fmt(100 * rms / this.diag, 3)} % of the bounding box diagonal)`),
      el('p', { class: 'muted' }, 'The colour on the right is each vertex\'s distance to the original.'));
  }

  showComponent() {
    const { model, state } = this;
    const k = state.k;
    const moved = model.positions(model.componentInfluences(k, state.steps), model.meanTranslation);
    const mean = model.positions(model.componentInfluences(k, [0, 0, 0, 0]), model.meanTranslation);
    const sigmas = model.quaternion ? DIMS.map((d, i) => `σ_${d} = ${fmt(model.sigma[model.names.indexOf(`c${k}.${d}`)])}`).join(', ')
      : `σ = ${fmt(model.sigma[k])}`;
    if (model.sparse) {
      const magnitude = model.magnitude(k);
      let centre = 0;
      for (let i = 1; i < magnitude.length; i += 1) if (magnitude[i] > magnitude[centre]) centre = i;
      const rest = model.positions(new Float64Array(model.M), model.meanTranslation);
      const top = magnitude[centre] || 1e-12;
      this.meshes[0].set(rest, colours(magnitude, top, 'sequential'));
      this.meshes[0].mark(centre, this.stage.radius * 0.04);
      this.labels[0].textContent = `component ${k + 1}: magnitude on the rest shape`;
      this.legendBox.replaceChildren(legend(`|u_${k + 1}| per vertex`, top, 'sequential'));
      this.centre = centre;
    } else {
      this.meshes[0].set(mean);
      this.meshes[0].mark(null);
      this.labels[0].textContent = 'mean shape';
      this.legendBox.replaceChildren();
    }
    const { errors } = vertexErrors(moved, mean);
    const top = Math.max(...errors);
    this.meshes[1].set(moved, top > 0 ? colours(errors, top, 'heat') : null);
    this.meshes[1].mark(null);
    const terms = (model.quaternion ? DIMS : ['']).map((d, i) => [state.steps[i], d ? `σ_${d}` : 'σ'])
      .filter(([s]) => s !== 0).map(([s, sym]) => `${s < 0 ? '−' : '+'} ${Math.abs(s).toFixed(1)} ${sym}`);
    this.labels[1].textContent = `${model.sparse ? 'rest shape' : 'mean shape'} ${terms.length ? `${terms.join(' ')} along component ${k + 1}` : '(move a slider)'}`;
    if (top > 0 && !model.sparse) this.legendBox.replaceChildren(legend('displacement per vertex', top, 'heat'));
    this.stats.replaceChildren(el('p', {}, `Component ${k + 1} of ${model.K}: ${sigmas}.`),
      el('p', { class: 'muted' }, `Largest displacement: ${fmt(top)} (${fmt(100 * top / this.diag, 3)} % of the diagonal).`));
  }
}

run().catch(showError);
