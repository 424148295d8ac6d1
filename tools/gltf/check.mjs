// Checks GLB files the way a consumer would: the Khronos glTF validator, then three.js's GLTFLoader.
//
//   node tools/gltf/check.mjs [--frames] FILE...
//
// Prints one JSON document: {"files": [{file, validator: {...}, three: {...}}, ...]}.
// validator: the report's issue counts and its error/warning messages.
// three: what GLTFLoader made of the file (vertex count, morph targets, animation tracks); with
// --frames also every keyframe replayed through three.js (AnimationMixer at each keyframe time,
// morphed positions from the geometry's morph attributes, then the mesh's world matrix), as
// flat [x, y, z, ...] arrays, one per frame.
// Exit status: 0 when every file was checked (whatever the verdicts), 2 on bad usage.
import { readFile } from 'node:fs/promises';
import validator from 'gltf-validator';
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { MeshoptDecoder } from 'three/addons/libs/meshopt_decoder.module.js';

const args = process.argv.slice(2);
const withFrames = args.includes('--frames');
const files = args.filter((a) => a !== '--frames');
if (files.length === 0) {
  console.error('usage: node check.mjs [--frames] FILE...');
  process.exit(2);
}

async function validate(file, bytes) {
  const report = await validator.validateBytes(new Uint8Array(bytes), {
    uri: file, maxIssues: 200, writeTimestamp: false,
  });
  const issues = report.issues;
  return {
    version: report.validatorVersion,
    errors: issues.numErrors, warnings: issues.numWarnings, infos: issues.numInfos, hints: issues.numHints,
    messages: issues.messages.map((m) => ({ code: m.code, severity: m.severity, pointer: m.pointer, message: m.message })),
    extensions: report.info ? report.info.extensionsUsed || [] : [],
  };
}

function replay(gltf, mesh) {
  const clip = gltf.animations[0];
  const geometry = mesh.geometry;
  const base = geometry.attributes.position;
  const morphs = geometry.morphAttributes.position || [];
  const relative = geometry.morphTargetsRelative;
  const mixer = new THREE.AnimationMixer(gltf.scene);
  const action = mixer.clipAction(clip);
  action.setLoop(THREE.LoopOnce, 1);
  action.clampWhenFinished = true; // hold the last keyframe instead of wrapping to the first
  action.play();
  const times = clip.tracks[0].times;
  const frames = [];
  const v = new THREE.Vector3();
  for (let i = 0; i < times.length; i++) {
    mixer.setTime(times[i]);
    gltf.scene.updateMatrixWorld(true);
    const infl = mesh.morphTargetInfluences;
    const out = new Array(base.count * 3);
    for (let j = 0; j < base.count; j++) {
      let x = base.getX(j), y = base.getY(j), z = base.getZ(j);
      for (let m = 0; m < morphs.length; m++) {
        const w = infl[m];
        if (w === 0) continue;
        const a = morphs[m];
        if (relative) { x += w * a.getX(j); y += w * a.getY(j); z += w * a.getZ(j); }
        else { x += w * (a.getX(j) - base.getX(j)); y += w * (a.getY(j) - base.getY(j)); z += w * (a.getZ(j) - base.getZ(j)); }
      }
      v.set(x, y, z).applyMatrix4(mesh.matrixWorld);
      out[3 * j] = v.x; out[3 * j + 1] = v.y; out[3 * j + 2] = v.z;
    }
    frames.push(out);
  }
  return frames;
}

async function three(bytes) {
  const loader = new GLTFLoader();
  loader.setMeshoptDecoder(MeshoptDecoder);
  const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength);
  try {
    const gltf = await loader.parseAsync(buffer, '');
    let mesh = null;
    gltf.scene.traverse((o) => { if (!mesh && (o.isMesh || o.isPoints)) mesh = o; });
    if (!mesh) return { ok: false, error: 'no mesh in the scene' };
    const geometry = mesh.geometry;
    const result = {
      ok: true,
      vertices: geometry.attributes.position.count,
      indices: geometry.index ? geometry.index.count : 0,
      morphTargets: (geometry.morphAttributes.position || []).length,
      targetNames: Object.keys(mesh.morphTargetDictionary || {}),
      animations: gltf.animations.length,
      tracks: gltf.animations.length ? gltf.animations[0].tracks.map((t) => t.name) : [],
      duration: gltf.animations.length ? gltf.animations[0].duration : 0,
    };
    if (withFrames && gltf.animations.length) result.frames = replay(gltf, mesh);
    return result;
  } catch (err) {
    return { ok: false, error: String(err && err.stack ? err.stack : err) };
  }
}

const out = [];
for (const file of files) {
  const bytes = await readFile(file);
  out.push({ file, validator: await validate(file, bytes), three: await three(bytes) });
}
process.stdout.write(JSON.stringify({ files: out }) + '\n');
