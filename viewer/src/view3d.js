// three.js views: a mesh (or two side by side) with orbit and zoom, flat or smooth shading, a
// wireframe toggle, vertex colours and marker points; rendered on demand (no animation loop).
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

export const BACKGROUND = 0xe9ecef;

export function webglAvailable() {
  try {
    const c = document.createElement("canvas");
    return !!(c.getContext("webgl2") || c.getContext("webgl"));
  } catch {
    return false;
  }
}

function geometry(vertices, faces, colors) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(vertices, 3));
  g.setIndex(new THREE.BufferAttribute(faces, 1));
  if (colors) g.setAttribute("color", new THREE.BufferAttribute(colors, 3));
  g.computeVertexNormals();
  g.computeBoundingSphere();
  return g;
}

function lights(scene) {
  scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 1.6));
  const key = new THREE.DirectionalLight(0xffffff, 1.6);
  key.position.set(1, 2, 3);
  scene.add(key);
  const rim = new THREE.DirectionalLight(0xffffff, 0.6);
  rim.position.set(-2, -1, -1);
  scene.add(rim);
}

/** One mesh view in `container` (its own WebGL canvas). */
export class MeshView {
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(BACKGROUND);
    container.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    lights(this.scene);
    this.camera = new THREE.PerspectiveCamera(35, 1, 0.01, 1000);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener("change", () => this.render());
    this.meshes = [];
    this.points = null;
    this.flat = false;
    this.wire = false;
    this.framed = false;
    this.renders = 0;
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  resize() {
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  material(colored) {
    return new THREE.MeshStandardMaterial({
      color: colored ? 0xffffff : 0x9fb8d6,
      vertexColors: !!colored,
      flatShading: this.flat,
      wireframe: this.wire,
      roughness: 0.65,
      metalness: 0.0,
      side: THREE.DoubleSide,
    });
  }

  /** Show `parts` ([{vertices, faces, colors?, offset?}]) in place of what was shown. */
  setMeshes(parts) {
    for (const m of this.meshes) {
      this.scene.remove(m);
      m.geometry.dispose();
      m.material.dispose();
    }
    this.meshes = parts.map((p) => {
      const mesh = new THREE.Mesh(geometry(p.vertices, p.faces, p.colors), this.material(p.colors));
      if (p.offset) mesh.position.set(...p.offset);
      this.scene.add(mesh);
      return mesh;
    });
    if (!this.framed) this.frame();
    this.render();
  }

  setMesh(vertices, faces, colors) {
    this.setMeshes([{ vertices, faces, colors }]);
  }

  /** Update the shown mesh's vertices in place (same faces): playback and slider answers. */
  updateVertices(vertices) {
    const mesh = this.meshes[0];
    const attr = mesh.geometry.getAttribute("position");
    if (attr.array.length !== vertices.length) return false;
    attr.array.set(vertices);
    attr.needsUpdate = true;
    mesh.geometry.computeVertexNormals();
    mesh.geometry.computeBoundingSphere();
    this.render();
    return true;
  }

  /** Marker points (a Float32Array of L x 3), or null for none. */
  setPoints(positions) {
    if (this.points) {
      this.scene.remove(this.points);
      this.points.geometry.dispose();
      this.points.material.dispose();
      this.points = null;
    }
    if (positions) {
      const g = new THREE.BufferGeometry();
      g.setAttribute("position", new THREE.BufferAttribute(positions, 3));
      const r = this.meshes.length ? this.meshes[0].geometry.boundingSphere.radius : 1;
      const m = new THREE.PointsMaterial({ color: 0xd0201a, size: r * 0.06, depthTest: false });
      this.points = new THREE.Points(g, m);
      this.points.renderOrder = 1;
      this.scene.add(this.points);
    }
    this.render();
  }

  setFlat(flat) {
    this.flat = flat;
    for (const m of this.meshes) {
      m.material.flatShading = flat;
      m.material.needsUpdate = true;
    }
    this.render();
  }

  setWireframe(wire) {
    this.wire = wire;
    for (const m of this.meshes) m.material.wireframe = wire;
    this.render();
  }

  /** Point the camera at everything shown. */
  frame() {
    const box = new THREE.Box3();
    for (const m of this.meshes) box.expandByObject(m);
    if (box.isEmpty()) return;
    const sphere = box.getBoundingSphere(new THREE.Sphere());
    const d = sphere.radius / Math.sin((this.camera.fov * Math.PI) / 360);
    this.controls.target.copy(sphere.center);
    this.camera.position.copy(sphere.center).add(new THREE.Vector3(0.35, 0.45, 1).normalize().multiplyScalar(d * 1.05));
    this.camera.near = d / 100;
    this.camera.far = d * 100;
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.framed = true;
  }

  render() {
    this.renderer.render(this.scene, this.camera);
    this.renders += 1;
    this.container.dataset.renders = String(this.renders);
  }
}

/** Small still renders of meshes into 2D canvases, through one shared offscreen WebGL renderer
 *  (a page has few WebGL contexts to spend). */
export class Thumbnailer {
  constructor(size = 150) {
    this.size = size;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    this.renderer.setSize(size * 2, size * 2, false);
    this.renderer.setClearColor(BACKGROUND);
    this.scene = new THREE.Scene();
    lights(this.scene);
    this.camera = new THREE.PerspectiveCamera(35, 1, 0.01, 1000);
  }

  /** Draw `mesh` ({vertices, faces}) into `canvas`, framed by `sphere` (shared by a row). */
  draw(canvas, mesh, sphere) {
    const g = geometry(mesh.vertices, mesh.faces);
    const m = new THREE.Mesh(g, new THREE.MeshStandardMaterial({ color: 0x9fb8d6, roughness: 0.65, side: THREE.DoubleSide }));
    this.scene.add(m);
    const d = sphere.radius / Math.sin((this.camera.fov * Math.PI) / 360);
    this.camera.position.copy(sphere.center).add(new THREE.Vector3(0.35, 0.45, 1).normalize().multiplyScalar(d * 1.05));
    this.camera.lookAt(sphere.center);
    this.camera.near = d / 100;
    this.camera.far = d * 100;
    this.camera.updateProjectionMatrix();
    this.renderer.render(this.scene, this.camera);
    canvas.width = this.size * 2;
    canvas.height = this.size * 2;
    canvas.getContext("2d").drawImage(this.renderer.domElement, 0, 0);
    this.scene.remove(m);
    g.dispose();
    m.material.dispose();
  }
}

export function boundingSphere(meshes) {
  const box = new THREE.Box3();
  const v = new THREE.Vector3();
  for (const m of meshes) {
    for (let i = 0; i < m.vertices.length; i += 3) box.expandByPoint(v.fromArray(m.vertices, i));
  }
  return box.getBoundingSphere(new THREE.Sphere());
}

/** Per-vertex colours (blue -> red) of `values` scaled to [0, max]. */
export function colormap(values, max) {
  const out = new Float32Array(values.length * 3);
  const c = new THREE.Color();
  for (let i = 0; i < values.length; i++) {
    const t = max > 0 ? Math.min(1, values[i] / max) : 0;
    c.setHSL(0.66 * (1 - t), 0.85, 0.5);
    out[3 * i] = c.r;
    out[3 * i + 1] = c.g;
    out[3 * i + 2] = c.b;
  }
  return out;
}
