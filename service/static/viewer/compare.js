// GET /v1/datasets/{id}/compare?jobs=a,b,...: jobs of one dataset side by side (chapters 6 and 7):
// their E_RMS against K and against memory on one set of axes, the same frame reconstructed by
// each, and the same component of each.
import {
  BasisModel, api, colours, config, el, fmt, legend, loadFrames, main, session, showError, vertexErrors,
} from './common.js';
import { COLOURS, linePlot } from './plots.js';
import { Stage, ShapeMesh } from './scene.js';

async function run() {
  const who = await session();
  if (!who) return;
  const dataset = await api(`/v1/datasets/${config.dataset}`);
  const jobs = await Promise.all(config.jobs.map((id) => api(`/v1/jobs/${id}`)));
  const [results, models, frames] = await Promise.all([
    Promise.all(jobs.map((j) => api(`/v1/jobs/${j.id}/artifacts/result.json`))),
    Promise.all(jobs.map((j) => BasisModel.load(`/v1/jobs/${j.id}/artifacts/basis.glb`))),
    loadFrames(dataset.id),
  ]);
  window.qshapeView = new Comparison(dataset, jobs, results, models, frames);
  window.qshapeReady = true;
}

class Comparison {
  constructor(dataset, jobs, results, models, frames) {
    Object.assign(this, { dataset, jobs, results, models, frames });
    this.labels = jobs.map((j, i) => `${j.method} K=${models[i].K}`);
    this.state = { t: 0, k: 0 };
    const name = dataset.filename;
    const trainTest = [];
    const memory = [];
    results.forEach((r, i) => {
      const c = r.error_curves;
      if (!c || !c.components) return;
      const colour = COLOURS[i % COLOURS.length];
      trainTest.push({ name: `${this.labels[i]} training`, x: c.components, y: c.train_erms, colour, marker: 'circle' });
      if (c.test_erms) trainTest.push({ name: `${this.labels[i]} held-out`, x: c.components, y: c.test_erms, colour, marker: 'square', dash: '5 3' });
      memory.push({ name: this.labels[i], x: c.memory_floats, y: c.test_erms || c.train_erms, colour });
    });
    const held = results.some((r) => r.error_curves && r.error_curves.test_erms);
    this.frameInput = el('input', { type: 'range', min: 0, max: frames.f - 1, value: 0, step: 1, 'aria-label': 'frame' });
    this.frameInput.addEventListener('input', () => this.setFrame(Number(this.frameInput.value)));
    const kMax = Math.max(...models.map((m) => m.K));
    this.kInput = el('input', { type: 'range', min: 0, max: kMax - 1, value: 0, step: 1, 'aria-label': 'component' });
    this.kInput.addEventListener('input', () => this.setComponent(Number(this.kInput.value)));
    this.frameLabel = el('span', { class: 'value' });
    this.kLabel = el('span', { class: 'value' });
    main().replaceChildren(
      el('h1', {}, `Comparing ${jobs.length} jobs on ${name}`),
      el('p', { class: 'lead' }, `${frames.f} frames × ${frames.n} vertices. Lower curves are better: E_RMS is the root-mean-square `,
        'distance of the reconstructed vertices to the original ones. Against memory, a method wins when it reaches an error with ',
        'fewer stored numbers (a quaternion component stores 4n numbers, a real one 3n). ', el('a', { href: '/' }, 'All jobs')),
      el('div', { class: 'plots' },
        linePlot({ title: `${name}: E_RMS against K`, xLabel: 'components K', yLabel: 'E_RMS', series: trainTest, logY: true, integerX: true }),
        linePlot({ title: `${name}: ${held ? 'held-out ' : ''}E_RMS against memory`, xLabel: 'floats stored (basis)', yLabel: 'E_RMS',
          series: memory, logX: true, logY: true })),
      el('h2', {}, 'The same frame, reconstructed by each'),
      el('div', { class: 'controls panel' }, el('label', {}, 'Frame ', this.frameLabel), this.frameInput,
        this.frameLegend = el('div', { class: 'inline-legend' })),
      this.frameGrid = el('div', { class: 'grid-views' }),
      el('h2', {}, 'The same component of each'),
      el('div', { class: 'controls panel' }, el('label', {}, 'Component ', this.kLabel), this.kInput,
        el('p', { class: 'muted' }, 'PCA and QPCA: the mean shape moved by 2 standard deviations along the component, coloured by how far each vertex moves; sparse methods: the component\'s magnitude on the rest shape.')),
      this.componentGrid = el('div', { class: 'grid-views' }));
    const view = (grid, caption) => {
      const canvas = el('canvas');
      const figcaption = el('figcaption', {}, caption);
      grid.append(el('figure', {}, canvas, figcaption));
      return { stage: new Stage(canvas, 1), caption: figcaption };
    };
    this.frameViews = [{ ...view(this.frameGrid, 'original'), model: null }]
      .concat(models.map((m, i) => ({ ...view(this.frameGrid, this.labels[i]), model: m })));
    this.componentViews = models.map((m, i) => ({ ...view(this.componentGrid, this.labels[i]), model: m }));
    for (const v of [...this.frameViews, ...this.componentViews]) {
      v.mesh = new ShapeMesh(models[0].index, frames.n);
      v.stage.add(0, v.mesh);
      v.stage.frame(frames.vertices.subarray(0, 3 * frames.n));
    }
    this.update();
  }

  /** The plots on the page: their titles and the names of the series each one draws. */
  plots() {
    return [...document.querySelectorAll('.plot')].map((plot) => ({ title: plot.dataset.title,
      series: [...plot.querySelectorAll('path.series')].map((path) => path.dataset.name) }));
  }

  /** The E_RMS of the current frame per job (in the order of the page). */
  frameErms() { return this.erms; }

  setFrame(t) { this.state.t = Math.max(0, Math.min(this.frames.f - 1, Math.round(t))); this.update(); }

  setComponent(k) { this.state.k = Math.max(0, Math.round(k)); this.update(); }

  update() {
    const { t, k } = this.state;
    const n3 = this.frames.n * 3;
    const orig = this.frames.vertices.subarray(t * n3, (t + 1) * n3);
    this.frameLabel.textContent = `${t + 1} of ${this.frames.f}`;
    this.kLabel.textContent = `${k + 1}`;
    // every reconstruction coloured on one scale: the largest vertex error of any of them
    const shown = this.frameViews.slice(1).map((v) => {
      const recon = v.model.positions(v.model.frameInfluences(t), v.model.frameTranslation(t));
      return { v, recon, ...vertexErrors(orig, recon) };
    });
    const top = Math.max(1e-12, ...shown.map((s) => Math.max(...s.errors)));
    this.frameViews[0].mesh.set(orig);
    this.frameViews[0].stage.render();
    this.erms = shown.map((s) => s.rms);
    shown.forEach(({ v, recon, errors, rms }, i) => {
      v.mesh.set(recon, colours(errors, top, 'heat'));
      v.caption.textContent = `${this.labels[i]}: E_RMS ${fmt(rms, 4)}`;
      v.stage.render();
    });
    this.frameLegend.replaceChildren(legend('error per vertex, one scale for all (input units)', top, 'heat'));
    this.componentViews.forEach((v, i) => {
      const m = v.model;
      if (k >= m.K) {
        v.mesh.set(m.positions(m.frameInfluences(t), m.frameTranslation(t)));
        v.caption.textContent = `${this.labels[i]}: has no component ${k + 1}`;
      } else if (m.sparse) {
        const magnitude = m.magnitude(k);
        v.mesh.set(m.positions(new Float64Array(m.M), m.meanTranslation), colours(magnitude, Math.max(...magnitude) || 1e-12, 'sequential'));
        v.caption.textContent = `${this.labels[i]}: component ${k + 1}, |u| per vertex`;
      } else {
        // the part of the weight that varies most (a quaternion component has four)
        const parts = m.names.map((_, j) => j).filter((j) => m.component[j] === k);
        const d = m.dim[parts.reduce((a, b) => (m.sigma[b] > m.sigma[a] ? b : a), parts[0])];
        const steps = [0, 0, 0, 0]; steps[d] = 2;
        const moved = m.positions(m.componentInfluences(k, steps), m.meanTranslation);
        const mean = m.positions(m.componentInfluences(k, [0, 0, 0, 0]), m.meanTranslation);
        const { errors } = vertexErrors(moved, mean);
        v.mesh.set(moved, colours(errors, Math.max(...errors) || 1e-12, 'heat'));
        v.caption.textContent = `${this.labels[i]}: mean + 2σ along component ${k + 1}${m.quaternion ? ` (${'wxyz'[d]})` : ''}`;
      }
      v.stage.render();
    });
  }
}

run().catch(showError);
