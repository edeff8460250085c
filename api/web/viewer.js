// The finished scene in 3D: scene.glb (three.js GLTFLoader) and the background rows of
// scene.ply (Spark, a Gaussian-splat renderer for three.js; the objects are the GLB's
// meshes), both in the glTF frame (+Y up; world
// (x, y, z) -> (x, z, -y), docs/conventions.md). The camera starts where the panorama
// was taken, the world origin, looking at the panorama's middle column (world +Y, glTF
// -Z). Node extras (label, instance, asset) are the GLB's userData.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const ROOM = "room";  // the GLB node of the room mesh (pipeline/export/glb.py)

export class SceneViewer {
  constructor(container, onPick) {
    this.container = container;
    this.onPick = onPick;
    // preserveDrawingBuffer: the canvas can be read back (tests, screenshots).
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    this.renderer.setClearColor(0x20242a);
    container.append(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
    const sun = new THREE.DirectionalLight(0xffffff, 1.5);
    sun.position.set(2, 5, 3);
    this.scene.add(sun);
    this.camera = new THREE.PerspectiveCamera(75, 2, 0.02, 200);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.objects = new THREE.Group();
    this.room = new THREE.Group();
    this.splats = new THREE.Group();
    this.scene.add(this.objects, this.room, this.splats);
    this.home();
    this.controls.addEventListener("change", () => this.draw());
    new ResizeObserver(() => this.resize()).observe(container);
    this.pickAt();
    this.resize();
  }

  /** The panorama camera: at the origin, a little behind the orbit target ahead of it. */
  home() {
    this.camera.position.set(0, 0, 0.05);
    this.controls.target.set(0, 0, -0.05);
    this.controls.update();
  }

  /** Stay at the panorama camera, turned towards `group`'s centre. */
  face(group) {
    const box = new THREE.Box3().setFromObject(group);
    if (box.isEmpty()) return;
    const dir = box.getCenter(new THREE.Vector3());
    if (dir.lengthSq() < 1e-6) return;
    dir.normalize().multiplyScalar(0.05);
    this.camera.position.copy(dir).negate();
    this.controls.target.copy(dir);
    this.controls.update();
  }

  resize() {
    const w = this.container.clientWidth, h = Math.min(Math.round(w / 2), 560);
    this.renderer.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.draw();
  }

  draw() { this.renderer.render(this.scene, this.camera); }

  /** Add the scene GLB (ArrayBuffer): objects and room go to their own groups. */
  async loadGlb(bytes) {
    const gltf = await new GLTFLoader().parseAsync(bytes, "");
    for (const node of [...gltf.scene.children]) (node.name === ROOM ? this.room : this.objects).add(node);
    this.face(this.objects);
    this.draw();
  }

  /** Add a Gaussian-splat PLY (ArrayBuffer) through Spark. */
  async loadSplats(bytes) {
    const { SparkRenderer, SplatMesh } = await import("@sparkjsdev/spark");
    if (!this.spark) {
      this.spark = new SparkRenderer({ renderer: this.renderer });
      this.scene.add(this.spark);
    }
    const mesh = new SplatMesh({ fileBytes: new Uint8Array(bytes) });
    await mesh.initialized;
    this.splatCount = (this.splatCount || 0) + (mesh.packedSplats ?? mesh.extSplats)?.numSplats;  // for the tests
    this.splats.add(mesh);
    // Spark sorts splats between frames: draw a few more once it has.
    for (let i = 0; i < 10; i++) { await new Promise((ok) => requestAnimationFrame(ok)); this.draw(); }
  }

  show(part, visible) { this[part].visible = visible; this.draw(); }

  /** Which object is under canvas pixel (x, y), CSS pixels; null for none. */
  objectAt(x, y) {
    const canvas = this.renderer.domElement;
    const ndc = new THREE.Vector2(x / canvas.clientWidth * 2 - 1, -(y / canvas.clientHeight) * 2 + 1);
    const ray = new THREE.Raycaster();
    ray.setFromCamera(ndc, this.camera);
    const hit = ray.intersectObjects(this.objects.visible ? this.objects.children : [], true)[0];
    if (!hit) return null;
    let node = hit.object;
    while (node.parent && node.parent !== this.objects) node = node.parent;
    return { name: node.name, ...node.userData };
  }

  pickAt() {
    const canvas = this.renderer.domElement;
    let down = null;
    canvas.addEventListener("pointerdown", (ev) => { down = [ev.offsetX, ev.offsetY]; });
    canvas.addEventListener("pointerup", (ev) => {
      // A click, not the end of an orbit drag.
      if (down && Math.hypot(ev.offsetX - down[0], ev.offsetY - down[1]) < 4) this.onPick(this.objectAt(ev.offsetX, ev.offsetY));
      down = null;
    });
  }
}
