// Copies the browser assets the service ships into service/static/vendor, from the npm packages
// pinned in this folder's package-lock.json (three.js and its loaders for the viewer, Swagger UI and
// ReDoc for /docs and /redoc) and from clients/three (the project's own quaternion-basis decoder).
// The copies are committed, so that `pip install` alone serves them and nothing loads from the internet.
//
//   npm ci --prefix tools/viewer && node tools/viewer/build.mjs           # write the copies
//   node tools/viewer/build.mjs --check                                  # exit 1 if a copy differs
import { mkdirSync, readFileSync, writeFileSync, existsSync, readdirSync, statSync, rmSync } from 'node:fs';
import { dirname, join, relative } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const repo = join(here, '..', '..');
const modules = join(here, 'node_modules');
const out = join(repo, 'service', 'static', 'vendor');

const FILES = [
  ['three/build/three.module.js', 'three/three.module.js'],
  ['three/build/three.core.js', 'three/three.core.js'],
  ['three/LICENSE', 'three/LICENSE'],
  ['three/examples/jsm/loaders/GLTFLoader.js', 'three/addons/loaders/GLTFLoader.js'],
  ['three/examples/jsm/utils/BufferGeometryUtils.js', 'three/addons/utils/BufferGeometryUtils.js'],
  ['three/examples/jsm/utils/SkeletonUtils.js', 'three/addons/utils/SkeletonUtils.js'],
  ['three/examples/jsm/controls/OrbitControls.js', 'three/addons/controls/OrbitControls.js'],
  ['three/examples/jsm/libs/meshopt_decoder.module.js', 'three/addons/libs/meshopt_decoder.module.js'],
  ['swagger-ui-dist/swagger-ui-bundle.js', 'swagger-ui/swagger-ui-bundle.js'],
  ['swagger-ui-dist/swagger-ui.css', 'swagger-ui/swagger-ui.css'],
  ['swagger-ui-dist/LICENSE', 'swagger-ui/LICENSE'],
  ['redoc/bundles/redoc.standalone.js', 'redoc/redoc.standalone.js'],
  ['redoc/LICENSE', 'redoc/LICENSE'],
].map(([from, to]) => [join(modules, from), join(out, to)]);
FILES.push([join(repo, 'clients', 'three', 'quaternion-basis.js'), join(out, 'qshape', 'quaternion-basis.js')]);

const check = process.argv.includes('--check');
const wanted = new Set(FILES.map(([, to]) => to));
const listed = (dir) => (existsSync(dir) ? readdirSync(dir).flatMap((name) => {
  const path = join(dir, name);
  return statSync(path).isDirectory() ? listed(path) : [path];
}) : []);
let differ = [];
for (const [from, to] of FILES) {
  if (!existsSync(from)) {
    console.error(`missing ${relative(repo, from)}: run npm ci --prefix tools/viewer`);
    process.exit(2);
  }
  const data = readFileSync(from);
  if (check) {
    if (!existsSync(to) || !readFileSync(to).equals(data)) differ.push(relative(repo, to));
  } else {
    mkdirSync(dirname(to), { recursive: true });
    writeFileSync(to, data);
  }
}
for (const path of listed(out)) {
  if (wanted.has(path)) continue;
  if (check) differ.push(`${relative(repo, path)} (not a copy of a pinned file)`);
  else rmSync(path);
}
if (differ.length) {
  console.error(`service/static/vendor differs from the pinned packages: ${differ.join(', ')}\n` +
                'run: npm ci --prefix tools/viewer && node tools/viewer/build.mjs');
  process.exit(1);
}
console.log(check ? `service/static/vendor: ${FILES.length} files equal the pinned packages` :
                    `wrote ${FILES.length} files to service/static/vendor`);
