// GET /: the caller's datasets and jobs, links to each job's viewer and to comparisons.
import { api, bytes, el, main, session, showError } from './common.js';

async function all(path) {
  const items = [];
  let offset = 0;
  while (offset !== null && items.length < 5000) {
    const page = await api(`${path}?limit=1000&offset=${offset}`);
    items.push(...page.items);
    offset = page.next_offset;
  }
  return items;
}

async function run() {
  const who = await session();
  if (!who) return;
  const [datasets, jobs] = await Promise.all([all('/v1/datasets'), all('/v1/jobs')]);
  const names = Object.fromEntries(datasets.map((d) => [d.id, d.filename]));
  const page = [el('h1', {}, 'Shape spaces'),
    el('p', { class: 'lead' }, 'Each dataset is a mesh sequence (frames of one mesh); each job builds a low-dimensional shape ',
      'space of it with one method. Open a job to see its components and how well it reconstructs the frames, or tick ',
      'several succeeded jobs of one dataset and compare them.')];
  if (!datasets.length) {
    page.push(el('p', { class: 'panel' }, 'No datasets yet. Upload one with ', el('code', {}, 'POST /v1/datasets'),
      ' (see ', el('a', { href: '/docs' }, 'the API documentation'), ').'));
  }
  for (const d of datasets) {
    const mine = jobs.filter((j) => j.dataset_id === d.id);
    const compare = el('button', { disabled: true, 'data-dataset': d.id }, 'Compare selected');
    const boxes = [];
    const rows = mine.map((j) => {
      const box = el('input', { type: 'checkbox', value: j.id, disabled: j.state !== 'succeeded', 'aria-label': `select ${j.id}` });
      boxes.push(box);
      box.addEventListener('change', () => {
        const n = boxes.filter((b) => b.checked).length;
        compare.disabled = n < 1 || n > 8;
      });
      return el('tr', { 'data-job': j.id }, el('td', {}, box),
        el('td', {}, j.state === 'succeeded' ? el('a', { href: `/v1/jobs/${j.id}/view` }, j.method) : j.method),
        el('td', {}, j.n_components ?? (j.spec.n_components ?? '')),
        el('td', { class: `state-${j.state}` }, j.state === 'running' ? `running ${Math.round(100 * j.progress.fraction)} %` : j.state),
        el('td', { class: 'muted' }, j.id), el('td', { class: 'muted' }, new Date(j.timings.created_at).toLocaleString()));
    });
    compare.addEventListener('click', () => {
      const ids = boxes.filter((b) => b.checked).map((b) => b.value);
      location.assign(`/v1/datasets/${d.id}/compare?jobs=${ids.join(',')}`);
    });
    page.push(el('section', { class: 'panel', 'data-dataset': d.id },
      el('h2', {}, d.filename, ' ', el('span', { class: 'muted' },
        `${d.n_frames} frames × ${d.n_vertices} vertices, ${bytes(d.size_bytes)}`)),
      rows.length ? el('table', {}, el('thead', {}, el('tr', {}, el('th', {}, ''), el('th', {}, 'method'), el('th', {}, 'K'),
        el('th', {}, 'state'), el('th', {}, 'job'), el('th', {}, 'created'))), el('tbody', {}, rows))
        : el('p', { class: 'muted' }, 'No jobs on this dataset yet.'),
      rows.length ? el('p', {}, compare) : null));
  }
  const orphans = jobs.filter((j) => !names[j.dataset_id]);
  if (orphans.length) page.push(el('p', { class: 'muted' }, `${orphans.length} jobs of deleted datasets are not shown.`));
  main().replaceChildren(...page);
  window.qshapeReady = true;
}

run().catch(showError);
