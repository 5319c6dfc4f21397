// scanrig correspondence editor: the 3D preview of one expression's solved shape (three.js).
//
// The server sends vertices in the cylinder's frame (mm; x to the subject's left, y up, z out of
// the face), so the camera looks down -z at the face.  Vertices are coloured by their distance
// from the neutral (grey: still, then yellow to red up to the shape's largest motion): a spike or
// a fold from a bad correspondence shows as a hot spot where the skin should be still.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

async function floats(path) {
  const r = await fetch(path, { cache: "no-store" });
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return new Float32Array(await r.arrayBuffer());
}

function heat(t, out, i) {  // t in [0, 1]: grey (still) -> yellow -> red
  const g = 0.62;
  if (t < 0.5) { const s = t / 0.5; out[i] = g + (1 - g) * s; out[i + 1] = g + (0.85 - g) * s; out[i + 2] = g * (1 - s); }
  else { const s = (t - 0.5) / 0.5; out[i] = 1; out[i + 1] = 0.85 * (1 - s); out[i + 2] = 0; }
}

export async function createPreview(canvas, legend) {
  const mesh = await (await fetch("/api/mesh.json", { cache: "no-store" })).json();
  const neutral = await floats("/api/neutral/shape.bin");
  const geometry = new THREE.BufferGeometry();
  const positions = new THREE.BufferAttribute(neutral.slice(), 3);
  const colours = new THREE.BufferAttribute(new Float32Array(neutral.length).fill(0.62), 3);
  geometry.setAttribute("position", positions);
  geometry.setAttribute("color", colours);
  geometry.setIndex(new THREE.BufferAttribute(Uint32Array.from(mesh.faces), 1));
  geometry.computeVertexNormals();
  geometry.computeBoundingSphere();

  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x000000);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 1.6));
  const key = new THREE.DirectionalLight(0xffffff, 1.4);
  key.position.set(0.4, 0.6, 1);
  scene.add(key);
  scene.add(new THREE.Mesh(geometry, new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.8, side: THREE.DoubleSide })));

  const { center, radius } = geometry.boundingSphere;
  const camera = new THREE.PerspectiveCamera(30, 1, radius / 50, radius * 20);
  camera.position.set(center.x, center.y, center.z + radius * 3.6);
  const controls = new OrbitControls(camera, canvas);
  controls.target.copy(center);
  controls.update();
  const render = () => {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (w && h && (canvas.width !== Math.round(w * renderer.getPixelRatio()))) {
      renderer.setSize(w, h, false);
      camera.aspect = w / h;
      camera.updateProjectionMatrix();
    }
    renderer.render(scene, camera);  // not controls.update(): it dispatches "change", which calls this
  };
  controls.addEventListener("change", render);
  window.addEventListener("resize", render);

  const state = { name: null, version: -1, maxDisplacementMm: 0, vertices: mesh.vertices };

  // Show expression `name`'s shape from its solve number `version` (the state's solve.version).
  state.update = async (name, version) => {
    const shape = await floats(`/api/expr/${name}/shape.bin`);
    if (shape.length !== neutral.length) throw new Error(`shape of ${name}: ${shape.length / 3} vertices, mesh has ${neutral.length / 3}`);
    let top = 0;
    const d = new Float32Array(mesh.vertices);
    for (let v = 0; v < mesh.vertices; v++) {
      const i = 3 * v;
      d[v] = Math.hypot(shape[i] - neutral[i], shape[i + 1] - neutral[i + 1], shape[i + 2] - neutral[i + 2]);
      if (d[v] > top) top = d[v];
    }
    const scale = Math.max(top, 1e-3);
    for (let v = 0; v < mesh.vertices; v++) heat(d[v] / scale, colours.array, 3 * v);
    positions.array.set(shape);
    positions.needsUpdate = colours.needsUpdate = true;
    geometry.computeVertexNormals();
    Object.assign(state, { name, version, maxDisplacementMm: top });
    legend.textContent = `colour: distance from the neutral, grey 0 → red ${top.toFixed(1)} mm`;
    render();
  };

  // No solve to show (the expression failed): the neutral, uncoloured.
  state.clear = () => {
    positions.array.set(neutral);
    colours.array.fill(0.62);
    positions.needsUpdate = colours.needsUpdate = true;
    geometry.computeVertexNormals();
    Object.assign(state, { name: null, version: -1, maxDisplacementMm: 0 });
    legend.textContent = "no solve";
    render();
  };

  // Vertex v's current position (mm, cylinder frame): for tests.
  state.vertex = (v) => Array.from(positions.array.slice(3 * v, 3 * v + 3));
  render();
  return state;
}
