// The shellpga viewer: one page over the service's REST API (README "Viewer", docs/design.md).
import { ApiError, Coalescer, apiKey, getJSON, getMesh, jobEvents, meshArrays, request, setApiKey } from "./api.js";
import { readMeshFile } from "./meshfile.js";
import { playFrames } from "./playback.js";
import { plot } from "./plots.js";
import { MeshView, Thumbnailer, boundingSphere, colormap, webglAvailable } from "./view3d.js";

const $ = (sel) => document.querySelector(sel);
const FINAL = new Set(["succeeded", "failed", "cancelled"]);
const MODE_ROW = 3; // modes shown as p_-j, mean, p_j

const state = {
  models: [],
  model: null, // the model shown: ModelInfo
  mean: null,
  jobs: new Map(), // id -> JobInfo
  watching: new Set(),
  playback: null,
  timings: {},
};
window.shellpgaViewer = state; // read by the tests and benchmarks/bench_viewer.py

// --- messages ------------------------------------------------------------------------------------

function showError(e, what = "") {
  const box = $("#error");
  let text = e instanceof ApiError ? e.detail : String(e && e.message ? e.message : e);
  if (e instanceof ApiError && (e.status === 401 || e.status === 403)) {
    text = `API key refused (${e.status}): ${e.detail}. Enter a key with the right scope above.`;
  }
  box.textContent = what ? `${what}: ${text}` : text;
  box.hidden = false;
}

function clearError() {
  $("#error").hidden = true;
  $("#error").textContent = "";
}

function status(text) {
  $("#status").textContent = text;
}

function fmt(v, digits = 3) {
  if (v === null || v === undefined) return "";
  if (typeof v !== "number") return String(v);
  if (v !== 0 && (Math.abs(v) < 1e-3 || Math.abs(v) >= 1e5)) return v.toExponential(2);
  return String(+v.toFixed(digits));
}

function bytes(n) {
  return n >= 1 << 20 ? `${(n / (1 << 20)).toFixed(1)} MiB` : `${(n / 1024).toFixed(1)} KiB`;
}

function cell(row, text, cls) {
  const td = row.insertCell();
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

function button(label, onclick, aria) {
  const b = document.createElement("button");
  b.type = "button";
  b.textContent = label;
  if (aria) b.setAttribute("aria-label", aria);
  b.addEventListener("click", onclick);
  return b;
}

// --- views ---------------------------------------------------------------------------------------

const GL = webglAvailable();
let modelView = null;
let fitView = null;
let projectionView = null;
let thumbs = null;

function makeViews() {
  if (!GL) {
    for (const id of ["#model-view", "#fit-view", "#projection-view"]) {
      $(id).textContent = "WebGL is not available in this browser: the 3D views are off.";
    }
    return;
  }
  modelView = new MeshView($("#model-view"));
  fitView = new MeshView($("#fit-view"));
  projectionView = new MeshView($("#projection-view"));
  thumbs = new Thumbnailer();
  $("#wireframe").addEventListener("change", (e) => {
    for (const v of [modelView, fitView, projectionView]) v.setWireframe(e.target.checked);
  });
  $("#shading").addEventListener("change", (e) => {
    for (const v of [modelView, fitView, projectionView]) v.setFlat(e.target.value === "flat");
  });
}

// --- models --------------------------------------------------------------------------------------

function buildSeconds(info) {
  const s = info.stats && info.stats.seconds;
  if (typeof s === "number") return s;
  if (s && typeof s.total === "number") return s.total;
  return null;
}

async function loadModels() {
  const { models } = await getJSON("/v1/models");
  const infos = await Promise.all(models.map((m) => getJSON(`/v1/models/${m.id}`)));
  state.models = infos;
  const body = $("#models-table tbody");
  body.replaceChildren();
  for (const m of infos) {
    const row = body.insertRow();
    row.dataset.modelId = m.id;
    cell(row, m.name);
    cell(row, m.id.slice(0, 12)).title = m.id;
    cell(row, m.n);
    cell(row, m.vertices);
    cell(row, m.coarse_vertices);
    cell(row, m.K);
    cell(row, m.J);
    cell(row, bytes(m.bytes));
    const s = buildSeconds(m);
    cell(row, s === null ? m.source : `${s.toFixed(1)} s`);
    row.insertCell().appendChild(button("View", () => openModel(m.id, { scroll: true }).catch((e) => showError(e, "model")), `view model ${m.name}`));
  }
  if (!infos.length) {
    const row = body.insertRow();
    const td = cell(row, "no models yet: build one below (Jobs)");
    td.colSpan = 10;
  }
  return infos;
}

async function openModel(id, { scroll = false } = {}) {
  clearError();
  const info = await getJSON(`/v1/models/${id}`);
  state.model = info;
  $("#model-name").textContent = `${info.name} (n ${info.n}, ${info.vertices} vertices, K ${info.K}, J ${info.J})`;
  status(`loading the mean of ${info.name}`);
  const r = await request(`/v1/models/${id}/mean?format=json`);
  const t0 = performance.now(); // loaded: from the answer's arrival to the first frame drawn
  const mean = meshArrays(await r.json());
  state.mean = mean;
  if (modelView) {
    modelView.framed = false;
    modelView.setMesh(mean.vertices, mean.faces);
    firstRenderTiming(t0);
  }
  $("#model-view").dataset.shape = "mean";
  makeSliders(info);
  drawModelPlots(info);
  status(`${info.name}: the mean`);
  if (scroll) $("#model").scrollIntoView();
  modeRow(info, mean).catch((e) => showError(e, "variations"));
}

/** Milliseconds from the mean's answer (JSON parsed, geometry built, shaders compiled) to its
 *  first frame drawn (a pixel read back: the frame is done). */
function firstRenderTiming(t0) {
  const gl = modelView.renderer.getContext();
  gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
  state.timings.firstRenderMs = performance.now() - t0;
  $("#model-view").dataset.firstRenderMs = state.timings.firstRenderMs.toFixed(1);
}

function drawModelPlots(info) {
  const ev = info.eigenvalues.map((y, i) => ({ x: i + 1, y: Math.max(y, 0), title: `eigenvalue ${i + 1}: ${fmt(y)}` }));
  plot($("#spectrum-plot"), ev, { xlabel: "j", ylabel: "eigenvalue", ymin: 0, label: "eigenvalue spectrum" });
  const comp = info.compactness
    .slice(0, info.J)
    .map((y, i) => ({ x: i + 1, y: y ?? 0, title: `first ${i + 1} mode(s): ${fmt(100 * (y ?? 0), 1)} % of the variance` }));
  plot($("#compactness-plot"), comp, { xlabel: "modes j", ylabel: "variance fraction", ymin: 0, ymax: 1, label: "compactness" });
}

// --- sliders and /reconstruct --------------------------------------------------------------------

/** alpha (p_-J..p_-1, p_1..p_J) and rho of the sliders: beta_j in [-2, 2]; a sum of |beta| past 1
 *  is reached by rho (extrapolation: the shape inside the polyhedron, followed further). */
function slidersToShape(J) {
  const beta = [];
  for (let j = 1; j <= J; j++) beta.push(+$(`#beta-${j}`).value);
  const total = beta.reduce((s, b) => s + Math.abs(b), 0);
  const scale = Math.max(1, total);
  const alpha = new Array(2 * J).fill(0);
  beta.forEach((b, i) => {
    const j = i + 1;
    if (b > 0) alpha[J + j - 1] = b / scale;
    else if (b < 0) alpha[J - j] = -b / scale;
  });
  const rho = +$("#rho").value / scale;
  return { alpha, rho };
}

const reconstruct = new Coalescer(
  async ({ id, alpha, rho, level }) => {
    const t0 = performance.now();
    const r = await request(`/v1/models/${id}/reconstruct?format=json`, { method: "POST", json: { alpha, rho, level } });
    const mesh = meshArrays(await r.json());
    return { mesh, ms: performance.now() - t0 };
  },
  ({ mesh, ms }, { id, alpha, rho, level }) => {
    if (!state.model || state.model.id !== id) return;
    if (modelView && !modelView.updateVertices(mesh.vertices)) modelView.setMesh(mesh.vertices, mesh.faces);
    const view = $("#model-view");
    view.dataset.shape = JSON.stringify({ alpha, rho });
    view.dataset.level = level;
    $("#shape-info").textContent = `alpha [${alpha.map((a) => fmt(a, 2)).join(", ")}], rho ${fmt(rho)} (${level}, ${ms.toFixed(0)} ms)`;
    clearError();
  },
  (e) => showError(e, "reconstruct"),
);

function makeSliders(info) {
  const box = $("#mode-sliders");
  box.replaceChildren();
  for (let j = 1; j <= info.J; j++) {
    const div = document.createElement("div");
    div.className = "slider";
    div.innerHTML = `<label for="beta-${j}">mode ${j}</label>
      <input type="range" id="beta-${j}" min="-2" max="2" step="0.05" value="0" aria-describedby="beta-${j}-out">
      <output id="beta-${j}-out" for="beta-${j}">0</output>`;
    box.appendChild(div);
  }
  $("#rho").value = "1";
  $("#rho-out").textContent = "1.00";
  $("#shape-info").textContent = "";
  for (const input of [...box.querySelectorAll("input"), $("#rho")]) {
    input.oninput = () => onSlider(input, "coarse");
    input.onchange = () => onSlider(input, "full");
  }
}

function onSlider(input, level) {
  const out = document.getElementById(`${input.id}-out`);
  if (out) out.textContent = (+input.value).toFixed(2);
  if (!state.model) return;
  const shape = slidersToShape(state.model.J);
  // dragging: the coarse mesh answers fastest; on release (change) the full mesh
  reconstruct.submit({ id: state.model.id, ...shape, level });
}

$("#reset-shape").addEventListener("click", () => {
  if (!state.model) return;
  for (const input of document.querySelectorAll("#mode-sliders input")) input.value = "0";
  $("#rho").value = "1";
  for (const o of document.querySelectorAll("#sliders output")) o.textContent = o.id === "rho-out" ? "1.00" : "0";
  if (modelView && state.mean) {
    modelView.setMesh(state.mean.vertices, state.mean.faces);
    $("#model-view").dataset.shape = "mean";
    $("#shape-info").textContent = "";
  }
});

async function modeRow(info, mean) {
  const row = $("#mode-row");
  row.replaceChildren();
  if (!thumbs) return;
  const J = Math.min(info.J, MODE_ROW);
  for (let j = 1; j <= J; j++) {
    const [minus, plus] = await Promise.all([
      getMesh(`/v1/models/${info.id}/variations/${j}?t=-1`),
      getMesh(`/v1/models/${info.id}/variations/${j}?t=1`),
    ]);
    if (state.model !== info) return;
    const fig = document.createElement("figure");
    const triple = document.createElement("div");
    triple.className = "triple";
    const sphere = boundingSphere([minus, mean, plus]);
    for (const [mesh, label] of [
      [minus, `p_-${j}`],
      [mean, "mean"],
      [plus, `p_${j}`],
    ]) {
      const c = document.createElement("canvas");
      c.setAttribute("role", "img");
      c.setAttribute("aria-label", `${label} of mode ${j}`);
      c.title = label;
      thumbs.draw(c, mesh, sphere);
      triple.appendChild(c);
    }
    fig.appendChild(triple);
    const cap = document.createElement("figcaption");
    cap.textContent = `mode ${j}: p_-${j}, mean, p_${j}`;
    fig.appendChild(cap);
    row.appendChild(fig);
  }
}

// --- jobs ----------------------------------------------------------------------------------------

// A row is built once and updated in place, so a Cancel button stays the same element (and
// clickable) while progress events arrive.
function jobRow(job) {
  state.jobs.set(job.id, job);
  const body = $("#jobs-table tbody");
  let row = body.querySelector(`tr[data-job-id="${job.id}"]`);
  if (!row) row = newJobRow(body, job);
  row.dataset.state = job.state;
  row.querySelector(".kind").textContent = job.kind + (job.source === "demo" ? " (demo)" : "");
  row.querySelector(".state").textContent = job.state;
  row.querySelector(".stage").textContent = job.stage;
  row.querySelector("progress").value = job.progress;
  row.querySelector(".percent").textContent = ` ${Math.round(100 * job.progress)}%`;
  const model = row.querySelector(".model");
  model.textContent = job.model_id ? job.model_id.slice(0, 12) : "";
  model.title = job.model_id || "";
  row.querySelector(".error").textContent = job.error || "";
  const act = row.querySelector(".actions");
  if (FINAL.has(job.state)) act.replaceChildren();
  else if (!act.firstChild) {
    act.appendChild(button("Cancel", () => cancelJob(job.id), `cancel job ${job.id.slice(0, 8)}`));
  }
}

function newJobRow(body, job) {
  const row = document.createElement("tr");
  row.dataset.jobId = job.id;
  cell(row, job.id.slice(0, 8)).title = job.id;
  for (const cls of ["kind", "state", "stage"]) cell(row, "", cls);
  const td = row.insertCell();
  td.className = "progress";
  const bar = document.createElement("progress");
  bar.max = 1;
  bar.setAttribute("aria-label", `progress of job ${job.id.slice(0, 8)}`);
  const percent = document.createElement("span");
  percent.className = "percent";
  td.append(bar, percent);
  for (const cls of ["model", "error", "actions"]) cell(row, "", cls);
  body.prepend(row);
  return row;
}

async function cancelJob(id) {
  try {
    await request(`/v1/jobs/${id}`, { method: "DELETE" });
    jobRow(await getJSON(`/v1/jobs/${id}`));
  } catch (e) {
    showError(e, "cancel");
  }
}

function watchJob(id) {
  if (state.watching.has(id)) return;
  state.watching.add(id);
  jobEvents(id, (kind, job) => {
    jobRow(job);
    if (kind === "end" && job.state === "succeeded" && job.kind === "build") {
      status(`build ${id.slice(0, 8)} succeeded: model ${job.model_id.slice(0, 12)}`);
      loadModels().catch((e) => showError(e, "models"));
    }
  })
    .catch((e) => showError(e, "job events"))
    .finally(() => state.watching.delete(id));
}

async function loadJobs() {
  const { jobs } = await getJSON("/v1/jobs");
  const ids = new Set(jobs.map((job) => job.id));
  for (const row of [...$("#jobs-table tbody").rows]) {
    if (!ids.has(row.dataset.jobId)) row.remove();
  }
  for (const job of jobs.slice().reverse()) {
    jobRow(job);
    if (!FINAL.has(job.state)) watchJob(job.id);
  }
}

async function loadDatasets() {
  const { datasets } = await getJSON("/v1/datasets");
  const sel = $("#build-dataset");
  sel.replaceChildren();
  for (const d of datasets) {
    const o = document.createElement("option");
    o.value = d.id;
    o.textContent = `${d.name} (${d.n} meshes, ${d.vertices} vertices)`;
    sel.appendChild(o);
  }
}

const NUMBER_FIELDS = ["K", "J", "variance", "coarse_vertices", "mu", "lam", "eta", "length_scale", "max_iter", "tol"];

$("#build-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const form = new FormData(ev.target);
  const body = { dataset_id: form.get("dataset_id") };
  for (const f of NUMBER_FIELDS) {
    const v = String(form.get(f) || "").trim();
    if (v !== "") body[f] = Number(v);
  }
  for (const f of ["name", "modes_by"]) {
    const v = String(form.get(f) || "").trim();
    if (v) body[f] = v;
  }
  if (form.get("fine_relaxation")) body.fine_relaxation = true;
  try {
    clearError();
    const accepted = await getJSON("/v1/models", { method: "POST", json: body });
    status(`build ${accepted.job_id.slice(0, 8)} accepted`);
    jobRow(await getJSON(`/v1/jobs/${accepted.job_id}`));
    watchJob(accepted.job_id);
  } catch (e) {
    showError(e, "build");
  }
});

// --- fits: playback ------------------------------------------------------------------------------

async function loadFits() {
  const { sessions } = await getJSON("/v1/fits");
  const sel = $("#fit-session");
  const keep = sel.value;
  sel.replaceChildren();
  for (const s of sessions) {
    const o = document.createElement("option");
    o.value = s.id;
    const model = state.models.find((m) => m.id === s.model_id);
    o.textContent = `${s.id.slice(0, 8)}: ${model ? model.name : s.model_id.slice(0, 12)}, ${s.frames} frames`;
    sel.appendChild(o);
  }
  if (keep) sel.value = keep;
}

function markerPoints(layout, faces, vertices) {
  const out = [];
  if (layout.vertex_ids) {
    for (const v of layout.vertex_ids) out.push(vertices[3 * v], vertices[3 * v + 1], vertices[3 * v + 2]);
  } else if (layout.face_ids) {
    layout.face_ids.forEach((f, i) => {
      const b = layout.barycentric[i];
      for (let c = 0; c < 3; c++) {
        let s = 0;
        for (let k = 0; k < 3; k++) s += b[k] * vertices[3 * faces[3 * f + k] + c];
        out.push(s);
      }
    });
  }
  return new Float32Array(out);
}

// The recorded markers of one frame (L rows [x, y, z] or null for a missing one) as points.
function recordedPoints(rows) {
  const out = [];
  for (const row of rows) if (row) out.push(row[0], row[1], row[2]);
  return new Float32Array(out);
}

function stopPlayback() {
  const p = state.playback;
  if (p && p.timer) clearInterval(p.timer);
  if (p) p.timer = null;
}

async function play() {
  const id = $("#fit-session").value;
  if (!id) return showError("no fit session: create one over the API (POST /v1/fits)", "fits");
  stopPlayback();
  if (state.playback && state.playback.abort) state.playback.abort.abort();
  clearError();
  const session = await getJSON(`/v1/fits/${id}`);
  if (!session.frames) return showError(`session ${id.slice(0, 8)} has no frames yet`, "fits");
  const [seq, mean, recorded] = await Promise.all([
    getJSON(`/v1/fits/${id}/sequence`),
    getMesh(`/v1/models/${session.model_id}/mean`),
    // the markers as received; without them (a range past the server's limit) the layout's sites
    getJSON(`/v1/fits/${id}/markers?start=0&stop=${session.frames}`).catch(() => null),
  ]);
  const markers = recorded ? recorded.markers : null;
  const p = { id, session, seq, markers, faces: mean.faces, frames: [], index: 0, timer: null, abort: new AbortController(), plot: null };
  state.playback = p;
  p.plot = plot(
    $("#timeline-plot"),
    seq.frames.map((f) => ({
      x: f.frame,
      y: f.marker_rms,
      kind: f.provisional ? "provisional" : f.tracked ? "tracked" : f.refined ? "refined" : "point",
      title: `frame ${f.frame}: marker_rms ${fmt(f.marker_rms)}${f.tracked ? ", tracked" : f.refined ? ", tracked first, then refitted exactly" : ", exact fit"}${f.provisional ? ", provisional" : ""}${f.flags.length ? ` [${f.flags.join(", ")}]` : ""}`,
    })),
    { xlabel: "frame", ylabel: "marker_rms", ymin: 0, label: "marker_rms per frame" },
  );
  const tol = Math.max(0, +$("#fit-tolerance").value || 0);
  const path = `/v1/fits/${id}/frames?start=0&stop=${session.frames}&level=full&tolerance=${tol}`;
  status(`playing session ${id.slice(0, 8)}: ${session.frames} frames`);
  const show = () => {
    if (!p.frames.length) return;
    p.index = p.index % p.frames.length;
    showFrame(p, p.frames[p.index]);
    p.index += 1;
  };
  p.timer = setInterval(show, 125);
  await playFrames(
    path,
    () => {},
    (frame) => {
      p.frames.push(frame);
      if (p.frames.length === 1) {
        if (fitView) {
          fitView.framed = false;
          fitView.setMesh(frame.vertices, p.faces);
        }
        show();
      }
      $("#fit-view").dataset.received = String(p.frames.length);
    },
    p.abort.signal,
  );
}

function showFrame(p, frame) {
  const rec = p.seq.frames.find((f) => f.frame === frame.frame);
  const rows = p.markers ? p.markers[frame.frame] : null;
  const pts = rows ? recordedPoints(rows) : markerPoints(p.session.layout, p.faces, frame.vertices);
  if (fitView) {
    fitView.updateVertices(frame.vertices);
    fitView.setPoints(pts);
  }
  const how = rec ? (rec.provisional ? "provisional" : rec.tracked ? "tracked" : rec.refined ? "refitted exactly" : "exact fit") : "";
  $("#fit-frame").textContent =
    `frame ${frame.frame} of ${p.session.frames} (${frame.exact ? "keyframe, solved exactly" : `interpolated, error ${fmt(frame.error)}`}) · ` +
    `${pts.length / 3} markers (${rows ? "as recorded" : "the layout's sites on the fit"}) · marker distance (RMS) ${rec ? fmt(rec.marker_rms) : "?"}${how ? ` · ${how}` : ""}` +
    (rec && rec.flags.length ? ` · flags: ${rec.flags.join(", ")}` : "");
  $("#fit-view").dataset.frame = String(frame.frame);
  $("#fit-view").dataset.markers = rows ? "recorded" : "sites";
  if (p.plot) p.plot.cursorAt(frame.frame);
}

$("#fit-play").addEventListener("click", () => play().catch((e) => showError(e, "playback")));
$("#fit-pause").addEventListener("click", stopPlayback);
$("#fits-refresh").addEventListener("click", () => loadFits().catch((e) => showError(e, "fits")));

// --- projection ----------------------------------------------------------------------------------

async function projectFile(file) {
  if (!state.model) return showError("choose a model first (Models: View)", "projection");
  clearError();
  const model = state.model;
  status(`projecting ${file.name} onto ${model.name}`);
  const input = await readMeshFile(file);
  const rows = [];
  for (let i = 0; i < input.vertices.length; i += 3) rows.push([input.vertices[i], input.vertices[i + 1], input.vertices[i + 2]]);
  const res = await getJSON(`/v1/models/${model.id}/project`, { method: "POST", json: { vertices: rows, return_mesh: true } });
  const proj = new Float32Array(res.vertices.flat());
  const dist = new Float32Array(rows.length);
  let max = 0;
  let minx = Infinity;
  let maxx = -Infinity;
  for (let i = 0; i < rows.length; i++) {
    const dx = proj[3 * i] - rows[i][0];
    const dy = proj[3 * i + 1] - rows[i][1];
    const dz = proj[3 * i + 2] - rows[i][2];
    dist[i] = Math.hypot(dx, dy, dz);
    max = Math.max(max, dist[i]);
    minx = Math.min(minx, rows[i][0]);
    maxx = Math.max(maxx, rows[i][0]);
  }
  if (projectionView) {
    projectionView.framed = false;
    projectionView.setMeshes([
      { vertices: input.vertices, faces: input.faces },
      { vertices: proj, faces: input.faces, colors: colormap(dist, max), offset: [1.25 * (maxx - minx || 1), 0, 0] },
    ]);
  }
  $("#projection-info").textContent =
    `${file.name} (left) and its projection P[s] (right, blue 0 to red ${fmt(max)}: distance per vertex) · ` +
    `alpha [${res.alpha.map((a) => fmt(a, 3)).join(", ")}] · rho ${fmt(res.rho)} · residual W[s, P[s]] ${fmt(res.residual)}` +
    ` (the mean's: ${fmt(res.mean_residual)})${res.fell_back_to_mean ? ` · fell back to the mean: ${res.message}` : ""}`;
  $("#projection-view").dataset.projected = file.name;
  status(`projected ${file.name} in ${res.seconds.toFixed(2)} s`);
}

const drop = $("#drop-zone");
drop.addEventListener("dragover", (e) => {
  e.preventDefault();
  drop.classList.add("over");
});
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (e) => {
  e.preventDefault();
  drop.classList.remove("over");
  const f = e.dataTransfer.files[0];
  if (f) projectFile(f).catch((err) => showError(err, "projection"));
});
$("#mesh-file").addEventListener("change", (e) => {
  const f = e.target.files[0];
  if (f) projectFile(f).catch((err) => showError(err, "projection"));
});

// --- start ---------------------------------------------------------------------------------------

async function loadAll() {
  clearError();
  try {
    await loadModels();
  } catch (e) {
    showError(e, "models");
    status(e instanceof ApiError && e.status === 401 ? "an API key is needed" : "");
    return;
  }
  await Promise.all([
    loadJobs().catch((e) => showError(e, "jobs")),
    loadDatasets().catch((e) => showError(e, "datasets")),
    loadFits().catch((e) => showError(e, "fits")),
  ]);
  status(`${state.models.length} model(s)${apiKey() ? " (with the tab's API key)" : ""}`);
  const first = state.models[0];
  if (first && !state.model) await openModel(first.id).catch((e) => showError(e, "model"));
}

$("#key-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const input = $("#api-key");
  setApiKey(input.value.trim());
  input.value = "";
  input.placeholder = apiKey() ? "a key is kept for this tab" : "none";
  state.model = null;
  loadAll();
});
$("#key-forget").addEventListener("click", () => {
  setApiKey("");
  $("#api-key").placeholder = "none";
  status("the key is forgotten");
});
$("#models-refresh").addEventListener("click", () => loadModels().catch((e) => showError(e, "models")));
$("#jobs-refresh").addEventListener("click", () => loadJobs().catch((e) => showError(e, "jobs")));

if (apiKey()) $("#api-key").placeholder = "a key is kept for this tab";
makeViews();
loadAll();
