// scanrig viewer: the rig's neutral mesh with morph targets, every expression's texture blended
// on the GPU (a texture array) with the masks, sliders, live weights over a WebSocket, WebXR.
//
// Blending (method paper, equation 3), in the vertex shader through three.js morph targets and
// in the fragment shader for the textures:
//   position = b0 + sum_k w_k m_k (b_k - b0)        (masked offsets uploaded as the morph targets)
//   colour   = T0 + sum_k w_k M_k(uv) (T_k - T0)    (M_k = assigned regions of the RGBA mask image)
// With masks off, m_k = M_k = 1 (equation 1).  Colours are blended as stored (sRGB values), like
// scanrig.Rig.texture in Python.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { VRButton } from 'three/addons/webxr/VRButton.js';

const $ = (id) => document.getElementById(id);
const api = (window.scanrig = { ready: false, error: null, frames: 0, names: [] });

const VERTEX = /* glsl */ `
#include <common>
#include <morphtarget_pars_vertex>
varying vec2 vUv;
varying vec3 vViewPos;
void main() {
  vUv = uv;
  #include <begin_vertex>
  #include <morphtarget_vertex>
  #include <project_vertex>
  vViewPos = mvPosition.xyz;
}`;

const FRAGMENT = /* glsl */ `
precision highp sampler2DArray;
uniform sampler2DArray uTextures;   // layer 0: neutral, layer k + 1: expression k
uniform sampler2D uMasks;           // region masks (upper, eye_L, eye_R, lower) in RGBA
uniform sampler2D uTable;           // row 0: active (expression, weight); row 1: regions of each expression
uniform int uCount;
uniform bool uMasksOn;
uniform bool uHasMasks;
uniform bool uTextured;
varying vec2 vUv;
varying vec3 vViewPos;
void main() {
  vec3 n = normalize(cross(dFdx(vViewPos), dFdy(vViewPos)));
  if (!uTextured) {
    float shade = 0.2 + 0.8 * abs(n.z);
    gl_FragColor = vec4(vec3(0.8) * shade, 1.0);
    return;
  }
  vec3 base = texture(uTextures, vec3(vUv, 0.0)).rgb;
  vec4 region = texture(uMasks, vUv);
  vec3 colour = base;
  for (int i = 0; i < MAX_ACTIVE; i++) {
    if (i >= uCount) break;
    vec4 e = texelFetch(uTable, ivec2(i, 0), 0);
    float m = 1.0;
    if (uMasksOn && uHasMasks) {
      m = clamp(dot(texelFetch(uTable, ivec2(int(e.x), 1), 0), region), 0.0, 1.0);
    }
    colour += (e.y * m) * (texture(uTextures, vec3(vUv, e.x + 1.0)).rgb - base);
  }
  gl_FragColor = vec4(clamp(colour, 0.0, 1.0), 1.0);
}`;

// Same rule as scanrig.rig.canonical_name: case, separators and the side suffix's spelling ignored.
function canonical(name) {
  let s = String(name).trim().toLowerCase();
  s = s.replace(/(?:[\s_.\-]+(?:l|left)|left)$/, 'left').replace(/(?:[\s_.\-]+(?:r|right)|right)$/, 'right');
  return s.replace(/[^a-z0-9]/g, '');
}

function setStatus(text, isError = false) {
  const el = $('status');
  el.textContent = text;
  el.classList.toggle('error', isError);
}

async function fetchOk(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r;
}

// Decode the glb's embedded PNGs (neutral + one per expression) into one RGBA texture array.
async function loadTextureArray(parser, meshDef, count) {
  const json = parser.json;
  const extras = meshDef.extras || {};
  let order = null;
  if (Number.isInteger(extras.neutralTexture) && Array.isArray(extras.targetTextures)
      && extras.targetTextures.length === count) {
    order = [extras.neutralTexture, ...extras.targetTextures];
  } else {
    const mat = (json.materials || [])[meshDef.primitives[0].material ?? -1];
    const base = mat?.pbrMetallicRoughness?.baseColorTexture?.index;
    order = Array(count + 1).fill(base ?? null);
  }
  const sourceOf = (t) => (t === null || t === undefined ? null : json.textures[t].source);
  const first = sourceOf(order[0]);
  async function bitmap(imageIndex) {
    const img = json.images[imageIndex];
    const buf = await parser.getDependency('bufferView', img.bufferView);
    const blob = new Blob([buf], { type: img.mimeType || 'image/png' });
    return createImageBitmap(blob, { premultiplyAlpha: 'none', colorSpaceConversion: 'none' });
  }
  let size = 1;
  const neutralBmp = first === null ? null : await bitmap(first);
  if (neutralBmp) size = neutralBmp.width;
  const layers = count + 1;
  const data = new Uint8Array(size * size * 4 * layers);
  const canvas = new OffscreenCanvas(size, size);
  const ctx = canvas.getContext('2d', { willReadFrequently: true });
  const cache = new Map();
  for (let layer = 0; layer < layers; layer++) {
    const src = sourceOf(order[layer]);
    if (src === null) { data.fill(200, layer * size * size * 4, (layer + 1) * size * size * 4); continue; }
    if (!cache.has(src)) {
      const bmp = layer === 0 ? neutralBmp : await bitmap(src);
      ctx.clearRect(0, 0, size, size);
      ctx.drawImage(bmp, 0, 0, size, size);
      cache.set(src, ctx.getImageData(0, 0, size, size).data);
      if (bmp !== neutralBmp) bmp.close();
    }
    data.set(cache.get(src), layer * size * size * 4);
    if (cache.size > 2 && src !== first) cache.delete(src);
    if (layer % 8 === 7) setStatus(`textures ${layer + 1}/${layers}`);
  }
  if (neutralBmp) neutralBmp.close();
  const tex = new THREE.DataArrayTexture(data, size, size, layers);
  tex.format = THREE.RGBAFormat;
  tex.type = THREE.UnsignedByteType;
  tex.minFilter = THREE.LinearFilter;
  tex.magFilter = THREE.LinearFilter;
  tex.wrapS = tex.wrapT = THREE.ClampToEdgeWrapping;
  tex.generateMipmaps = false;
  tex.needsUpdate = true;
  return { texture: tex, size };
}

function makeMaterial(textures, masks, count) {
  const table = new THREE.DataTexture(new Float32Array(Math.max(count, 1) * 2 * 4), Math.max(count, 1), 2,
    THREE.RGBAFormat, THREE.FloatType);
  table.minFilter = table.magFilter = THREE.NearestFilter;
  table.needsUpdate = true;
  const material = new THREE.ShaderMaterial({
    vertexShader: VERTEX,
    fragmentShader: FRAGMENT,
    defines: { MAX_ACTIVE: Math.max(count, 1) },
    uniforms: {
      uTextures: { value: textures },
      uMasks: { value: masks.texture },
      uTable: { value: table },
      uCount: { value: 0 },
      uMasksOn: { value: true },
      uHasMasks: { value: masks.available },
      uTextured: { value: true },
    },
    side: THREE.DoubleSide,
  });
  material.userData.table = table;
  return material;
}

// Write the active expressions into row 0 of the material's table (row 1 holds the regions).
function updateTable(material, weights, only = null) {
  const table = material.userData.table;
  const data = table.image.data;
  let n = 0;
  const write = (k, w) => { data[n * 4] = k; data[n * 4 + 1] = w; data[n * 4 + 2] = 0; data[n * 4 + 3] = 0; n++; };
  if (only !== null) write(only, 1.0);
  else for (let k = 0; k < weights.length; k++) if (weights[k] > 1e-4) write(k, Math.min(Math.max(weights[k], 0), 1));
  material.uniforms.uCount.value = n;
  table.needsUpdate = true;
}

function maskedGeometry(raw, vmask, count) {
  const g = new THREE.BufferGeometry();
  g.setIndex(raw.index);
  for (const [name, attr] of Object.entries(raw.attributes)) g.setAttribute(name, attr);
  const vcount = raw.attributes.position.count;
  g.morphAttributes.position = raw.morphAttributes.position.map((src, k) => {
    const out = new Float32Array(vcount * 3);
    for (let i = 0; i < vcount; i++) {
      const m = vmask[k * vcount + i];
      out[i * 3] = src.getX(i) * m; out[i * 3 + 1] = src.getY(i) * m; out[i * 3 + 2] = src.getZ(i) * m;
    }
    return new THREE.Float32BufferAttribute(out, 3);
  });
  g.morphTargetsRelative = true;
  g.boundingSphere = raw.boundingSphere;
  return g;
}

function faceFrameMatrix(view) {
  // Rotation taking the face's (screen-right, up, towards-viewer) axes onto world x, y, z, centred.
  const m = new THREE.Matrix4();
  if (!view) return m;
  const x = new THREE.Vector3(...view.right), y = new THREE.Vector3(...view.up), z = new THREE.Vector3(...view.forward);
  m.makeBasis(x, y, z).transpose();
  const c = new THREE.Vector3(...view.target).applyMatrix4(m);
  m.setPosition(c.negate());
  return m;
}

async function main() {
  const manifest = await (await fetchOk('/api/manifest.json')).json();
  $('title').textContent = manifest.title;
  document.title = `scanrig · ${manifest.title}`;
  setStatus('loading rig.glb…');
  const gltf = await new GLTFLoader().loadAsync(manifest.glb);
  let mesh = null;
  gltf.scene.traverse((o) => { if (!mesh && o.isMesh && o.geometry.morphAttributes.position) mesh = o; });
  if (!mesh) gltf.scene.traverse((o) => { if (!mesh && o.isMesh) mesh = o; });
  if (!mesh) throw new Error('rig.glb has no mesh');
  const meshIndex = gltf.parser.associations.get(mesh)?.meshes ?? 0;
  const meshDef = gltf.parser.json.meshes[meshIndex];
  const raw = mesh.geometry;
  delete raw.morphAttributes.normal;
  raw.morphAttributes.position = raw.morphAttributes.position || [];
  const count = raw.morphAttributes.position.length;
  const names = (meshDef.extras && Array.isArray(meshDef.extras.targetNames) && meshDef.extras.targetNames.length === count)
    ? meshDef.extras.targetNames.slice() : Array.from({ length: count }, (_, k) => `target${k}`);
  if (manifest.names && (manifest.names.length !== count || manifest.names.some((n, k) => n !== names[k]))) {
    throw new Error('rig.glb and rig.json disagree on the expressions: rebuild the rig');
  }
  api.names = names;
  mesh.updateMorphTargets();
  const weights = mesh.morphTargetInfluences;

  setStatus('loading textures…');
  const { texture: textures, size } = await loadTextureArray(gltf.parser, meshDef, count);

  // Masks: region images (RGBA) + which regions each expression uses + per-vertex masks.
  const masks = { available: false, texture: new THREE.DataTexture(new Uint8Array([255, 255, 255, 255]), 1, 1) };
  masks.texture.needsUpdate = true;
  let masked = null;
  if (manifest.masks) {
    const [mbuf, vbuf] = await Promise.all([
      fetchOk('/api/masks.bin').then((r) => r.arrayBuffer()),
      fetchOk('/api/vertex_masks.bin').then((r) => r.arrayBuffer()),
    ]);
    const s = manifest.masks.size;
    masks.texture = new THREE.DataTexture(new Uint8Array(mbuf), s, s, THREE.RGBAFormat, THREE.UnsignedByteType);
    masks.texture.minFilter = masks.texture.magFilter = THREE.LinearFilter;
    masks.texture.needsUpdate = true;
    masks.available = true;
    masked = maskedGeometry(raw, new Float32Array(vbuf), count);
  }
  const material = makeMaterial(textures, masks, count);
  if (masks.available) {
    const data = material.userData.table.image.data;
    manifest.masks.assignment.forEach((a, k) => data.set(a, (count + k) * 4));
  }
  mesh.material = material;
  if (masked) mesh.geometry = masked;
  mesh.frustumCulled = false;

  // Scene, camera, controls.  The rig sits in `root`, turned so that the face looks along +z.
  const renderer = new THREE.WebGLRenderer({ antialias: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  renderer.setClearColor(0x30323a);
  $('view').appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  const root = new THREE.Group();
  root.matrixAutoUpdate = false;
  root.matrix.copy(faceFrameMatrix(manifest.view));
  scene.add(root);
  root.add(gltf.scene);
  scene.updateMatrixWorld(true);
  const meshInRoot = root.matrixWorld.clone().invert().multiply(mesh.matrixWorld);
  raw.computeBoundingSphere();
  const radius = manifest.view?.radius ?? raw.boundingSphere.radius;
  const camera = new THREE.PerspectiveCamera(30, 1, radius / 50, radius * 50);
  const home = new THREE.Vector3(0, 0, radius * 3.6);
  camera.position.copy(home);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.set(0, 0, 0);
  controls.update();

  // Side by side: the selected expression as captured (full weight, unmasked), or its input scan.
  const compareScene = new THREE.Scene();
  const compareRoot = new THREE.Group();
  compareRoot.matrixAutoUpdate = false;
  compareRoot.matrix.copy(root.matrix);
  compareScene.add(compareRoot);
  const compareMaterial = makeMaterial(textures, masks, count);
  compareMaterial.uniforms.uMasksOn.value = false;
  const compareMesh = new THREE.Mesh(raw, compareMaterial);
  compareMesh.frustumCulled = false;
  const meshHolder = new THREE.Group();
  meshHolder.matrixAutoUpdate = false;
  meshHolder.matrix.copy(meshInRoot);
  meshHolder.add(compareMesh);
  compareRoot.add(meshHolder);
  const scanCache = new Map();
  let scanObject = null;

  const state = { masks: true, texture: true, wireframe: false, compare: false, play: true, selected: 0 };
  const mixer = gltf.animations.length ? new THREE.AnimationMixer(gltf.scene) : null;
  let clipDuration = 0;
  if (mixer) {
    for (const clip of gltf.animations) { mixer.clipAction(clip).play(); clipDuration = Math.max(clipDuration, clip.duration); }
  } else {
    state.play = false;
  }
  $('opt-play').checked = state.play;
  $('opt-play').disabled = !mixer;
  $('opt-masks').disabled = !masks.available;
  if (!masks.available) { $('opt-masks').checked = false; state.masks = false; }

  function applyOptions() {
    mesh.geometry = state.masks && masked ? masked : raw;
    material.uniforms.uMasksOn.value = state.masks;
    for (const m of [material, compareMaterial]) {
      m.uniforms.uTextured.value = state.texture;
      m.wireframe = state.wireframe;
    }
    if (scanObject) scanObject.material.wireframe = state.wireframe;
  }

  // Sliders.
  const regionsOf = (k) => masks.available ? manifest.masks.regions.filter((_, j) => manifest.masks.assignment[k][j] > 0.5).join('+') : '';
  const rows = names.map((name, k) => {
    const row = document.createElement('div');
    row.className = 'slider';
    row.dataset.index = k;
    row.innerHTML = `<span class="name" title="${name}">${name} <span class="regions">${regionsOf(k)}</span></span>`
      + `<input type="range" min="0" max="1" step="0.001" value="0" aria-label="${name}" data-name="${name}">`
      + '<span class="value">0.00</span>';
    const input = row.querySelector('input');
    input.addEventListener('input', () => {
      pause();
      weights[k] = parseFloat(input.value);
      select(k);
    });
    row.addEventListener('click', () => select(k));
    $('sliders').appendChild(row);
    return { row, input, value: row.querySelector('.value') };
  });
  let shown = new Float32Array(count).fill(-1);
  function refreshSliders() {
    for (let k = 0; k < count; k++) {
      if (Math.abs(shown[k] - weights[k]) > 5e-4) {
        rows[k].input.value = weights[k];
        rows[k].value.textContent = weights[k].toFixed(2);
        shown[k] = weights[k];
      }
    }
  }
  function pause() {
    if (state.play) { state.play = false; $('opt-play').checked = false; }
  }
  async function select(k) {
    state.selected = k;
    rows.forEach((r, j) => r.row.classList.toggle('selected', j === k));
    compareMesh.morphTargetInfluences.fill(0);
    if (count) compareMesh.morphTargetInfluences[k] = 1;
    updateTable(compareMaterial, null, k);
    const name = names[k];
    if (scanObject) { scanObject.parent.remove(scanObject); scanObject = null; }
    compareMesh.visible = true;
    if (manifest.scans && manifest.scans.includes(name)) {
      try {
        if (!scanCache.has(name)) scanCache.set(name, loadScan(name));
        const obj = await scanCache.get(name);
        if (state.selected === k) {
          scanObject = obj;
          compareRoot.add(obj);
          compareMesh.visible = false;
          applyOptions();
          $('compare-label').textContent = state.compare ? `input scan: ${name}${obj.userData.aligned ? '' : ' (not aligned)'}` : '';
          return;
        }
      } catch (err) {
        console.warn(`scan ${name}: ${err.message}`);
      }
    }
    $('compare-label').textContent = state.compare ? `captured: ${name}` : '';
  }
  async function loadScan(name) {
    const buf = await (await fetchOk(`/api/scan/${encodeURIComponent(name)}.bin`)).arrayBuffer();
    const hlen = new DataView(buf).getUint32(0, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, hlen)));
    let off = 4 + hlen;
    const take = (Type, n) => { const a = new Type(buf, off, n); off += n * Type.BYTES_PER_ELEMENT; return a; };
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(take(Float32Array, header.vertexCount * 3), 3));
    g.setIndex(new THREE.BufferAttribute(take(Uint32Array, header.faceCount * 3), 1));
    let mat;
    if (header.hasUV) {
      g.setAttribute('uv', new THREE.BufferAttribute(take(Float32Array, header.vertexCount * 2), 2));
      const bmp = await createImageBitmap(await (await fetchOk(`/api/scan/${encodeURIComponent(name)}.png`)).blob(),
        { colorSpaceConversion: 'none' });
      const t = new THREE.Texture(bmp);
      t.flipY = false;
      t.colorSpace = THREE.NoColorSpace;
      t.needsUpdate = true;
      mat = new THREE.MeshBasicMaterial({ map: t, side: THREE.DoubleSide });
    } else if (header.hasColors) {
      g.setAttribute('color', new THREE.BufferAttribute(take(Float32Array, header.vertexCount * 3), 3));
      mat = new THREE.MeshBasicMaterial({ vertexColors: true, side: THREE.DoubleSide });
    } else {
      mat = new THREE.MeshNormalMaterial({ side: THREE.DoubleSide });
    }
    const obj = new THREE.Mesh(g, mat);
    obj.userData.aligned = header.aligned;
    obj.frustumCulled = false;
    return obj;
  }

  // Options.
  const bind = (id, key) => $(id).addEventListener('change', (e) => {
    state[key] = e.target.checked;
    applyOptions();
    if (key === 'compare') { resize(); select(state.selected); }
  });
  bind('opt-masks', 'masks'); bind('opt-texture', 'texture'); bind('opt-wireframe', 'wireframe');
  bind('opt-compare', 'compare'); bind('opt-play', 'play');
  $('reset').addEventListener('click', () => { pause(); weights.fill(0); });

  // Live weights over the WebSocket.
  const dict = new Map();
  names.forEach((n, k) => { dict.set(n, k); const c = canonical(n); dict.set('~' + c, dict.has('~' + c) ? -1 : k); });
  const indexOf = (n) => (dict.has(n) ? dict.get(n) : (dict.get('~' + canonical(n)) ?? -1));
  function applyWeights(msg) {
    if (Array.isArray(msg.values)) {
      for (let k = 0; k < Math.min(count, msg.values.length); k++) weights[k] = Math.min(Math.max(+msg.values[k] || 0, 0), 1);
    } else if (msg.weights && typeof msg.weights === 'object') {
      for (const [n, v] of Object.entries(msg.weights)) {
        const k = indexOf(n);
        if (k >= 0) weights[k] = Math.min(Math.max(+v || 0, 0), 1);
      }
    }
  }
  let socket = null;
  api.messages = 0;
  function connect() {
    socket = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`);
    socket.onmessage = (ev) => {
      let msg;
      try { msg = JSON.parse(ev.data); } catch { return; }
      if (msg.type === 'weights') {
        pause();
        applyWeights(msg);
        api.messages++;
        $('live').textContent = `live weights${msg.frame !== undefined ? `: frame ${msg.frame}` : ''}`;
      }
    };
    socket.onopen = () => { api.connected = true; };
    socket.onclose = () => { api.connected = false; setTimeout(connect, 1000); };
    socket.onerror = () => {};
  }
  connect();

  // Layout and rendering.
  function resize() {
    const el = $('view');
    const w = Math.max(el.clientWidth, 1), h = Math.max(el.clientHeight, 1);
    renderer.setSize(w, h, true);
    camera.aspect = (state.compare ? w / 2 : w) / h;
    camera.updateProjectionMatrix();
  }
  window.addEventListener('resize', resize);
  resize();

  const clock = new THREE.Clock();
  let fpsFrames = 0, fpsStart = performance.now();
  function render() {
    updateTable(material, weights);
    const w = renderer.domElement.width / renderer.getPixelRatio();
    const h = renderer.domElement.height / renderer.getPixelRatio();
    if (state.compare && !renderer.xr.isPresenting) {
      renderer.setScissorTest(true);
      renderer.setViewport(0, 0, w / 2, h); renderer.setScissor(0, 0, w / 2, h);
      renderer.render(scene, camera);
      renderer.setViewport(w / 2, 0, w / 2, h); renderer.setScissor(w / 2, 0, w / 2, h);
      renderer.render(compareScene, camera);
      renderer.setScissorTest(false);
    } else {
      renderer.setViewport(0, 0, w, h);
      renderer.render(scene, camera);
    }
    api.frames++;
  }
  function loop() {
    const dt = clock.getDelta();
    if (mixer && state.play) mixer.update(dt);
    refreshSliders();
    render();
    fpsFrames++;
    const now = performance.now();
    if (now - fpsStart > 1000) {
      $('fps').textContent = `${(fpsFrames * 1000 / (now - fpsStart)).toFixed(0)} fps`;
      fpsFrames = 0; fpsStart = now;
    }
  }

  // WebXR: "Enter VR" puts the face half a metre in front of the viewer, at eye height.
  renderer.xr.enabled = true;
  document.body.appendChild(VRButton.createButton(renderer));
  const desk = root.matrix.clone();
  renderer.xr.addEventListener('sessionstart', () => {
    root.matrix.copy(new THREE.Matrix4().makeTranslation(0, 1.6, -0.5).multiply(desk));
  });
  renderer.xr.addEventListener('sessionend', () => { root.matrix.copy(desk); });
  renderer.setAnimationLoop(loop);

  // Scripting / test interface.
  Object.assign(api, {
    count, textureSize: size, hasMasks: masks.available, hasAnimation: !!mixer, clipDuration,
    setWeights(w) {
      pause();
      if (Array.isArray(w)) applyWeights({ values: w }); else applyWeights({ weights: w });
      render();
    },
    getWeights: () => Array.from(weights),
    setOption(key, value) {
      const el = $(`opt-${key}`);
      if (!el) throw new Error(`no option ${key}`);
      el.checked = !!value;
      el.dispatchEvent(new Event('change'));
      render();
    },
    select: (k) => select(k),
    seek(t) {  // animation time, seconds
      if (!mixer) return;
      pause();
      mixer.setTime(t);
      render();
    },
    render,
    project(points) {  // rig (glb) coordinates -> CSS pixels in the main view
      const rect = renderer.domElement.getBoundingClientRect();
      const vw = state.compare ? rect.width / 2 : rect.width;
      scene.updateMatrixWorld(true);
      camera.updateMatrixWorld(true);
      return points.map((p) => {
        const v = new THREE.Vector3(...p).applyMatrix4(mesh.matrixWorld).project(camera);
        return [(v.x + 1) / 2 * vw, (1 - v.y) / 2 * rect.height];
      });
    },
    measureFps(ms = 2000) {
      return new Promise((resolve) => {
        const f0 = api.frames, t0 = performance.now();
        setTimeout(() => resolve((api.frames - f0) * 1000 / (performance.now() - t0)), ms);
      });
    },
  });
  applyOptions();
  select(0);
  render();
  setStatus(`${count} expressions · ${raw.attributes.position.count} vertices · ${size}px textures`
    + (masks.available ? ' · masks' : '') + (mixer ? ` · animation ${clipDuration.toFixed(1)} s` : ''));
  api.ready = true;
}

main().catch((err) => {
  api.error = String(err && err.message ? err.message : err);
  setStatus(`error: ${api.error}`, true);
  console.error(err);
});
