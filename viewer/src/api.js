// The REST API as the viewer uses it: the same routes and API keys as every other client.
// The key is entered once and kept for the tab (sessionStorage); every request sends it as
// `Authorization: Bearer <key>`. Errors are the service's Problem bodies {"detail", "code"}.

const KEY_ITEM = "shellpga.apiKey";

export function apiKey() {
  return sessionStorage.getItem(KEY_ITEM) || "";
}

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY_ITEM, key);
  else sessionStorage.removeItem(KEY_ITEM);
}

export class ApiError extends Error {
  constructor(status, detail, code) {
    super(`${status}: ${detail}`);
    this.status = status;
    this.detail = detail;
    this.code = code;
  }
}

function headers(extra = {}) {
  const h = { ...extra };
  const key = apiKey();
  if (key) h.Authorization = `Bearer ${key}`;
  return h;
}

async function problem(r) {
  let detail = r.statusText || "request failed";
  let code = "";
  try {
    const body = await r.json();
    if (body && body.detail) detail = String(body.detail);
    if (body && body.code) code = String(body.code);
  } catch {
    /* not JSON: keep the status text */
  }
  return new ApiError(r.status, detail, code);
}

/** fetch `path` with the key; the Response (ApiError on an HTTP error). */
export async function request(path, { method = "GET", json, body, accept, signal } = {}) {
  const extra = {};
  if (json !== undefined) {
    extra["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  }
  if (accept) extra.Accept = accept;
  const r = await fetch(path, { method, body, headers: headers(extra), signal });
  if (!r.ok) throw await problem(r);
  return r;
}

export async function getJSON(path, options) {
  return (await request(path, options)).json();
}

/** A mesh from a mesh route asked as JSON: {vertices: Float32Array, faces: Uint32Array}. */
export async function getMesh(path, options = {}) {
  const sep = path.includes("?") ? "&" : "?";
  const m = await getJSON(`${path}${sep}format=json`, options);
  return meshArrays(m);
}

export function meshArrays(m) {
  return { vertices: new Float32Array(m.vertices.flat()), faces: new Uint32Array(m.faces.flat()) };
}

/**
 * A job's Server-Sent Events (GET /v1/jobs/{id}/events), read with fetch so that the key goes
 * in the Authorization header (EventSource cannot send one): onEvent(kind, job) per event until
 * the stream ends. Resolves when it ends; `signal` aborts it.
 */
export async function jobEvents(jobId, onEvent, signal) {
  const r = await request(`/v1/jobs/${jobId}/events`, { accept: "text/event-stream", signal });
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buffer += value;
    let cut;
    while ((cut = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, cut);
      buffer = buffer.slice(cut + 2);
      let kind = "message";
      const data = [];
      for (const line of block.split("\n")) {
        if (line.startsWith(":")) continue;
        const i = line.indexOf(":");
        const field = i < 0 ? line : line.slice(0, i);
        let v = i < 0 ? "" : line.slice(i + 1);
        if (v.startsWith(" ")) v = v.slice(1);
        if (field === "event") kind = v;
        else if (field === "data") data.push(v);
      }
      if (data.length) onEvent(kind, JSON.parse(data.join("\n")));
    }
  }
}

/**
 * Requests coalesced: at most one in flight, the latest wins. `submit(args)` starts `run(args)`
 * at once when idle, else keeps `args` as the next one (replacing any kept before: the values a
 * slider passed while a request was out are skipped). Every answer is shown as it comes (so a
 * drag shows shapes all along), and the last one is always that of the latest `submit`.
 */
export class Coalescer {
  constructor(run, onResult, onError) {
    this.run = run;
    this.onResult = onResult;
    this.onError = onError;
    this.pending = null;
    this.busy = false;
    this.sent = 0;
  }

  submit(args) {
    this.pending = args;
    if (!this.busy) this._next();
  }

  async _next() {
    const args = this.pending;
    this.pending = null;
    if (args === null) return;
    this.busy = true;
    this.sent += 1;
    try {
      this.onResult(await this.run(args), args);
    } catch (e) {
      if (this.pending === null) this.onError(e, args); // a newer request may still succeed
    } finally {
      this.busy = false;
      this._next();
    }
  }
}
