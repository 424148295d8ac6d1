// WebGL drawing for the viewer: a Stage is one canvas split into side-by-side views that share a
// camera (orbit with the mouse), each view a scene holding ShapeMeshes (a mesh whose positions and
// vertex colours the page sets).
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

export class ShapeMesh {
  constructor(index, n, { colour = 0xb8c4d6 } = {}) {
    this.geometry = new THREE.BufferGeometry();
    this.geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(3 * n), 3));
    this.geometry.setAttribute('color', new THREE.BufferAttribute(new Float32Array(3 * n).fill(1), 3));
    if (index) this.geometry.setIndex(new THREE.BufferAttribute(index, 1));
    this.material = new THREE.MeshStandardMaterial({ color: colour, vertexColors: false, roughness: 0.75, metalness: 0.0,
      side: THREE.DoubleSide, flatShading: false });
    this.object = new THREE.Mesh(this.geometry, this.material);
    this.object.frustumCulled = false;
    this.marker = null;
  }

  /** The positions drawn (Float32Array 3n, world coordinates) and, if given, vertex colours (3n). */
  set(positions, colours = null) {
    this.geometry.attributes.position.array.set(positions);
    this.geometry.attributes.position.needsUpdate = true;
    this.geometry.computeVertexNormals();
    this.geometry.computeBoundingSphere();
    const coloured = colours !== null;
    if (coloured) {
      this.geometry.attributes.color.array.set(colours);
      this.geometry.attributes.color.needsUpdate = true;
    }
    if (this.material.vertexColors !== coloured) {
      this.material.vertexColors = coloured;
      this.material.color.set(coloured ? 0xffffff : 0xb8c4d6);
      this.material.needsUpdate = true;
    }
  }

  positions() { return this.geometry.attributes.position.array; }

  /** A small sphere at vertex ``i`` (a sparse component's centre); null removes it. */
  mark(i, radius) {
    if (this.marker) { this.object.remove(this.marker); this.marker = null; }
    if (i === null || i === undefined) return;
    const p = this.positions();
    this.marker = new THREE.Mesh(new THREE.SphereGeometry(radius, 16, 12),
      new THREE.MeshBasicMaterial({ color: 0x00a86b, depthTest: false, transparent: true, opacity: 0.9 }));
    this.marker.renderOrder = 1; // drawn over the mesh: the centre may lie on its far side
    this.marker.position.set(p[3 * i], p[3 * i + 1], p[3 * i + 2]);
    this.object.add(this.marker);
  }
}

export class Stage {
  /** ``views``: how many side-by-side views the canvas holds. */
  constructor(canvas, views = 1) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
    this.renderer.setScissorTest(true);
    this.scenes = [];
    for (let v = 0; v < views; v += 1) {
      const scene = new THREE.Scene();
      scene.background = new THREE.Color(v % 2 ? 0xfbfbfd : 0xffffff);
      scene.add(new THREE.HemisphereLight(0xffffff, 0x8090a0, 1.6));
      const light = new THREE.DirectionalLight(0xffffff, 1.6);
      light.position.set(1, 2, 3);
      scene.add(light);
      this.scenes.push(scene);
    }
    this.camera = new THREE.PerspectiveCamera(35, 1, 0.001, 1000);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener('change', () => this.render());
    new ResizeObserver(() => this.render()).observe(canvas);
  }

  add(view, shapeMesh) { this.scenes[view].add(shapeMesh.object); }

  /** Frame the camera on positions (3n): the box's largest extent across the view. */
  frame(positions) {
    const box = new THREE.Box3();
    const v = new THREE.Vector3();
    for (let i = 0; i < positions.length; i += 3) box.expandByPoint(v.set(positions[i], positions[i + 1], positions[i + 2]));
    const centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3());
    const radius = Math.max(size.length() / 2, 1e-9);
    // up: y unless the shape is flat in y; look along the thinner of the two other axes, a little from above
    const upAxis = size.y >= 0.2 * Math.max(size.x, size.z) ? 1 : 2;
    const [thin, wide] = [0, 1, 2].filter((a) => a !== upAxis).sort((a, b) => size.getComponent(a) - size.getComponent(b));
    const axis = (a) => new THREE.Vector3().setComponent(a, 1);
    const view = axis(thin).addScaledVector(axis(wide), 0.35).addScaledVector(axis(upAxis), 0.3).normalize();
    this.camera.up.copy(axis(upAxis));
    const aspect = (this.canvas.clientWidth / this.scenes.length) / Math.max(1, this.canvas.clientHeight) || 1;
    const half = Math.atan(Math.tan(THREE.MathUtils.degToRad(this.camera.fov / 2)) * Math.min(1, aspect));
    const distance = (radius / Math.sin(half)) * 1.02;
    this.camera.position.copy(centre).addScaledVector(view, distance);
    this.camera.near = distance / 100; this.camera.far = distance * 100;
    this.controls.target.copy(centre);
    this.controls.update();
    this.radius = radius;
  }

  render() {
    const w = this.canvas.clientWidth; const h = this.canvas.clientHeight;
    if (!w || !h) return;
    const pr = this.renderer.getPixelRatio();
    if (this.canvas.width !== Math.floor(w * pr) || this.canvas.height !== Math.floor(h * pr)) this.renderer.setSize(w, h, false);
    const each = w / this.scenes.length;
    this.camera.aspect = each / h;
    this.camera.updateProjectionMatrix();
    this.scenes.forEach((scene, i) => {
      this.renderer.setViewport(i * each, 0, each, h);
      this.renderer.setScissor(i * each, 0, each, h);
      this.renderer.render(scene, this.camera);
    });
  }
}
