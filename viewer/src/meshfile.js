// Mesh files dropped on the page, read in the browser with their vertex order kept (the model's
// connectivity is by vertex id): PLY through three.js's PLYLoader, OBJ and OFF by a few lines.
import { PLYLoader } from "three/examples/jsm/loaders/PLYLoader.js";

function fromObj(text) {
  const v = [];
  const f = [];
  for (const line of text.split(/\r?\n/)) {
    const w = line.trim().split(/\s+/);
    if (w[0] === "v") v.push(+w[1], +w[2], +w[3]);
    else if (w[0] === "f") {
      const ids = w.slice(1).map((s) => parseInt(s.split("/")[0], 10));
      const n = v.length / 3;
      const idx = ids.map((i) => (i < 0 ? n + i : i - 1));
      for (let k = 1; k + 1 < idx.length; k++) f.push(idx[0], idx[k], idx[k + 1]);
    }
  }
  return { vertices: new Float32Array(v), faces: new Uint32Array(f) };
}

function fromOff(text) {
  const words = text.replace(/#.*$/gm, "").trim().split(/\s+/);
  let i = words[0].toUpperCase().endsWith("OFF") ? 1 : 0;
  const nv = +words[i];
  const nf = +words[i + 1];
  i += 3;
  const v = new Float32Array(3 * nv);
  for (let k = 0; k < 3 * nv; k++) v[k] = +words[i++];
  const f = [];
  for (let k = 0; k < nf; k++) {
    const n = +words[i++];
    const ids = words.slice(i, i + n).map(Number);
    i += n;
    for (let j = 1; j + 1 < n; j++) f.push(ids[0], ids[j], ids[j + 1]);
  }
  return { vertices: v, faces: new Uint32Array(f) };
}

/** {vertices: Float32Array, faces: Uint32Array} of a File. */
export async function readMeshFile(file) {
  const name = file.name.toLowerCase();
  if (name.endsWith(".ply")) {
    const g = new PLYLoader().parse(await file.arrayBuffer());
    if (!g.index) throw new Error(`${file.name}: a PLY without faces`);
    return { vertices: new Float32Array(g.getAttribute("position").array), faces: new Uint32Array(g.index.array) };
  }
  if (name.endsWith(".obj")) return fromObj(await file.text());
  if (name.endsWith(".off")) return fromOff(await file.text());
  throw new Error(`${file.name}: the viewer reads .ply, .obj and .off files`);
}
