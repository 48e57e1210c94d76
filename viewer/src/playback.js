// GET /v1/fits/{id}/frames: one binary stream (service/playback.py), read as it arrives.
//   uint32 LE n, n bytes of UTF-8 JSON (the header: frames, vertices, dtype "<f4"|"<f8",
//   record_bytes, ...), then `frames` records of record_bytes: int32 frame, uint8 exact,
//   3 pad bytes, float64 error (fraction of the mean's bounding-box diagonal), V x 3 vertices.
// onHeader(header) comes first, then onFrame({frame, exact, error, vertices: Float32Array}) per
// record as soon as its bytes are in: the first frames show before the last are decoded.
import { request } from "./api.js";

export async function playFrames(path, onHeader, onFrame, signal) {
  const r = await request(path, { accept: "application/vnd.shellpga.frames", signal });
  const reader = r.body.getReader();
  let buf = new Uint8Array(0);
  let header = null;
  let count = 0;
  const append = (chunk) => {
    const b = new Uint8Array(buf.length + chunk.length);
    b.set(buf);
    b.set(chunk, buf.length);
    buf = b;
  };
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    append(value);
    if (!header && buf.length >= 4) {
      const n = new DataView(buf.buffer, buf.byteOffset, 4).getUint32(0, true);
      if (buf.length >= 4 + n) {
        header = JSON.parse(new TextDecoder().decode(buf.subarray(4, 4 + n)));
        buf = buf.slice(4 + n);
        onHeader(header);
      }
    }
    if (!header) continue;
    const size = header.record_bytes;
    const V = header.vertices;
    const f64 = header.dtype === "<f8";
    let off = 0;
    while (buf.length - off >= size) {
      const rec = buf.slice(off, off + size); // aligned copy
      const dv = new DataView(rec.buffer);
      const data = f64 ? new Float32Array(new Float64Array(rec.buffer, 16, 3 * V)) : new Float32Array(rec.buffer, 16, 3 * V);
      onFrame({ frame: dv.getInt32(0, true), exact: dv.getUint8(4) === 1, error: dv.getFloat64(8, true), vertices: data });
      count += 1;
      off += size;
    }
    if (off) buf = buf.slice(off);
  }
  if (header && count !== header.frames) {
    throw new Error(`the playback stream ended after ${count} of ${header.frames} frames`);
  }
  return header;
}
