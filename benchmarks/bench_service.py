"""The service under load: projection throughput and the protocol overhead of fit streams.

    .venv/bin/python benchmarks/bench_service.py [--model model.spga] [--clients 1,4,16]
        [--requests 32] [--frames 30] [--markers 40] [--poses 0,1,3] [--repeat 3] [--json]
    .venv/bin/python benchmarks/bench_service.py --report run.json   # the summary of a --json run

A real server: `shellpga serve` in a subprocess on free loopback ports (HTTP and gRPC), with a
temporary --data-dir. Without --model it builds the demo tube model at its first start (the
script waits for /readyz "demo": "ready"); with --model the .spga file is uploaded
(POST /v1/models/upload) and the server runs --no-demo. The same model file is loaded here for
the in-process fits.

1. Projection: POST /v1/models/{id}/project with JSON {"vertices"} bodies of the model's
   training shapes (cycled; bodies encoded before the clock starts), from 1, 4 and 16 client
   threads (one httpx.Client each, one request in flight per client), `--requests` requests per
   level after one warm-up request per shape. Per level: requests per second (requests / wall
   time of the level), latency p50 / p90 / p99, and the server's own projection time (the
   reply's "seconds", median).
2. Fit streams: `--markers` vertex markers (random, seed 0) on a smooth motion of `--frames` frames
   (vertex blends of the rigidly aligned training shapes `--poses`, as in bench_projection.py),
   fitted at the coarse level with gamma 1 and max_rounds 12 (the service's defaults; `--tracking
   RADIUS`: sessions with tracked frames, answered at once) three ways: in-process
   (`shellpga.core.Fitter` on the same model file; a `StreamFitter` with --tracking), over the WebSocket /v1/fits/{id}/stream (binary float64 frames) and over gRPC
   FitStream; one frame in flight at a time (each frame sent after the previous reply), a fresh
   session / Fitter per pass, so frame 0 starts cold and frames 1.. warm from the frame before.
   Before timing, each way fits the first `--warmup` frames once (kernel compilation, connections).
   `--repeat` passes of each, the order rotated between passes. Per way: frames per second (frames
   / time of the pass), per-frame latency median / p90 over frames 1.. (warm), and for the two
   protocols the server's own fit time per frame (the reply's "seconds") and the overhead: median
   pass time over the in-process median pass time, minus 1. The alphas of the three ways are
   compared (max |difference|). A tracking session's pass ends once its provisional frames are
   refined (GET /v1/fits/{id} until `final`), which is not timed.

The machine's load average is printed before and after (`uptime`): on a shared machine every
figure is an upper bound. The server's log is kept when --keep-log is given (else removed with
its data directory); the count of its WARNING lines is reported (a frame retried cold, etc.).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_projection import motion  # noqa: E402
from shellpga.core import (  # noqa: E402
    FitOptions,
    Fitter,
    MarkerLayout,
    ModelSpace,
    StreamFitter,
    load_model,
)

REPO = Path(__file__).resolve().parents[1]
FIT = {"gamma": 1.0, "level": "coarse", "max_rounds": 12}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "load average: {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg())


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Serve:
    """`shellpga serve` on a free loopback HTTP port, gRPC on a free port (read from its log)."""

    def __init__(self, data_dir: Path, demo: bool):
        self.data_dir = data_dir
        self.demo = demo
        self.log_path = data_dir.parent / "server.log"
        self.proc: subprocess.Popen | None = None
        self.url = ""

    def start(self, timeout: float = 180.0) -> Serve:
        exe = Path(sys.executable).parent / "shellpga"
        env = {k: v for k, v in os.environ.items() if not k.startswith("SHELLPGA_")}
        env.update(
            JAX_PLATFORMS="cpu",
            SHELLPGA_JAX_CACHE=os.environ.get("SHELLPGA_JAX_CACHE", str(REPO / ".jax_cache")),
        )
        for _ in range(3):  # the free port may be taken in between
            port = free_port()
            cmd = [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port)]
            cmd += ["--grpc-port", "0", "--data-dir", str(self.data_dir), "--log-level", "info"]
            cmd += [] if self.demo else ["--no-demo"]
            with open(self.log_path, "wb") as out:
                self.proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
            self.url = f"http://127.0.0.1:{port}"
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and self.proc.poll() is None:
                try:
                    if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                        log(f"server up: {' '.join(cmd)}")
                        return self
                except httpx.HTTPError:
                    pass
                time.sleep(0.2)
            self.stop()
            if "address already in use" not in self.log().lower():
                break
        raise RuntimeError(f"the server did not start; its log:\n{self.log()[-4000:]}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    @property
    def grpc_target(self) -> str:
        found = re.findall(r"gRPC listening on (\S+)", self.log())
        if not found:
            raise RuntimeError(f"the server logged no gRPC address:\n{self.log()[-2000:]}")
        return found[-1]

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)


def wait_demo(url: str, timeout: float) -> str:
    """The demo model's id, once /readyz says it is ready."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        demo = httpx.get(url + "/readyz", timeout=10.0).json()["demo"]
        if demo["state"] != last:
            log(f"demo model: {demo['state']}")
            last = demo["state"]
        if demo["state"] == "ready":
            return demo["model_id"]
        if demo["state"] in ("failed", "off", "absent"):
            raise RuntimeError(f"demo model {demo}")
        time.sleep(1.0)
    raise RuntimeError(f"the demo model was not ready after {timeout} s")


def percentiles(xs, qs=(50, 90, 99)) -> dict:
    return {f"p{q}": float(np.percentile(xs, q)) for q in qs}


# --- 1. projection -------------------------------------------------------------------------------


class _Level:
    """The shared state of one concurrency level: the next request's number, the results."""

    def __init__(self, url, path, bodies, headers, n):
        self.url, self.path, self.bodies, self.headers = url, path, bodies, headers
        self.counter = iter(range(n))
        self.lock = threading.Lock()
        self.latency, self.server, self.errors = [], [], []

    def worker(self):
        """One client: its own connection, one request in flight, until `n` have been sent."""
        with httpx.Client(base_url=self.url, timeout=600.0) as c:
            while True:
                with self.lock:
                    i = next(self.counter, None)
                if i is None:
                    return
                body = self.bodies[i % len(self.bodies)]
                t0 = time.perf_counter()
                r = c.post(self.path, content=body, headers=self.headers)
                dt = time.perf_counter() - t0
                with self.lock:
                    if r.status_code == 200:
                        self.latency.append(dt)
                        self.server.append(r.json()["seconds"])
                    else:
                        self.errors.append(f"{r.status_code}: {r.text[:200]}")


def bench_projection(url: str, model_id: str, shapes: np.ndarray, clients: list[int], n: int):
    path = f"/v1/models/{model_id}/project"
    bodies = [json.dumps({"vertices": s.tolist()}).encode() for s in shapes]
    headers = {"content-type": "application/json"}
    with httpx.Client(base_url=url, timeout=600.0) as c:
        for b in bodies:  # warm-up: compilation, one per shape
            r = c.post(path, content=b, headers=headers)
            r.raise_for_status()
    rows = []
    for k in clients:
        level = _Level(url, path, bodies, headers, n)
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        threads = [threading.Thread(target=level.worker) for _ in range(k)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        lat, server, errors = level.latency, level.server, level.errors
        row = {
            "clients": k,
            "requests": n,
            "ok": len(lat),
            "errors": len(errors),
            "error_samples": errors[:3],
            "wall_seconds": wall,
            "requests_per_second": len(lat) / wall,
            **(percentiles(lat) if lat else {}),
            "server_seconds_median": float(np.median(server)) if server else None,
            "load_1min_before": load0,
            "load_1min_after": os.getloadavg()[0],
        }
        rows.append(row)
        log(json.dumps({"projection": row}))
    return rows


# --- 2. fit streams ------------------------------------------------------------------------------


def fit_options() -> FitOptions:
    """FIT as core options (`tracking_radius` in FIT: tracked frames)."""
    opts = {k: v for k, v in FIT.items() if k != "tracking_radius"}
    if "tracking_radius" in FIT:
        opts.update(tracking=True, tracking_radius=FIT["tracking_radius"])
    return FitOptions(**opts)


def fit_inprocess(space, layout, frames):
    """The frames through what a session fits with: a `StreamFitter` with tracking (answers at
    once; its exact fits in its worker, closed after the pass), else a `Fitter`."""
    options = fit_options()
    fitter = (
        StreamFitter(space, layout, options) if options.tracking else Fitter(space, layout, options)
    )
    fit = fitter.answer if options.tracking else fitter.fit
    out = []
    for x in frames:
        t0 = time.perf_counter()
        f = fit(x)
        dt = time.perf_counter() - t0
        out.append({"latency": dt, "server": None, "alpha": np.asarray(f.alpha).tolist()})
    if options.tracking:
        fitter.close(wait=True)
    return out


def open_session(url: str, model_id: str, ids) -> str:
    body = {"model_id": model_id, "layout": {"vertex_ids": [int(i) for i in ids]}, **FIT}
    r = httpx.post(url + "/v1/fits", json=body, timeout=60.0)
    if r.status_code != 201:
        raise RuntimeError(f"POST /v1/fits: {r.status_code} {r.text[:300]}")
    return r.json()["id"]


def fit_websocket(url: str, model_id: str, ids, frames):
    from websockets.sync.client import connect

    sid = open_session(url, model_id, ids)
    out = []
    ws_url = "ws://" + url[len("http://") :] + f"/v1/fits/{sid}/stream"
    with connect(ws_url, max_size=None, open_timeout=60) as ws:
        for x in frames:
            msg = np.ascontiguousarray(x, dtype="<f8").tobytes()
            t0 = time.perf_counter()
            ws.send(msg)
            reply = json.loads(ws.recv(timeout=600))
            dt = time.perf_counter() - t0
            if "error" in reply:
                raise RuntimeError(f"websocket frame {len(out)}: {reply}")
            out.append({"latency": dt, "server": reply["seconds"], "alpha": reply["alpha"]})
    wait_final(url, sid)
    return out


def wait_final(url: str, sid: str) -> None:
    """Until the session's provisional frames are refined (a tracking session's exact fits run
    after its stream; the next pass is not to share the cores with them)."""
    while not httpx.get(url + f"/v1/fits/{sid}", timeout=60.0).json().get("final", True):
        time.sleep(0.2)


def fit_grpc(url: str, target: str, model_id: str, ids, frames):
    import grpc
    from shellpga.api.grpc_stubs import shellpga_pb2 as pb
    from shellpga.api.grpc_stubs import shellpga_pb2_grpc as pb_grpc

    outbox: queue.Queue = queue.Queue()

    def requests():
        layout = pb.MarkerLayout(vertex_ids=[int(i) for i in ids])
        spec = pb.OpenFit(
            model_id=model_id,
            layout=layout,
            gamma=FIT["gamma"],
            level=FIT["level"],
            max_rounds=FIT["max_rounds"],
        )
        if "tracking_radius" in FIT:
            spec.tracking_radius = FIT["tracking_radius"]
        yield pb.FitRequest(open=spec)
        while (x := outbox.get()) is not None:
            yield pb.FitRequest(frame=pb.Frame(markers=x))

    out = []
    with grpc.insecure_channel(target) as channel:
        replies = pb_grpc.ShellPGAStub(channel).FitStream(requests())
        sid = next(replies).session_id
        try:
            for x in frames:
                flat = np.ravel(np.asarray(x, dtype=np.float64)).tolist()
                t0 = time.perf_counter()
                outbox.put(flat)
                r = next(replies).frame
                dt = time.perf_counter() - t0
                out.append({"latency": dt, "server": r.seconds, "alpha": list(r.alpha)})
        finally:
            outbox.put(None)
            for _ in replies:
                pass
    wait_final(url, sid)
    return out


def summarise_stream(passes):
    """Per way: the passes' totals and the per-frame latencies of frames 1.. (warm)."""
    totals = [sum(f["latency"] for f in p) for p in passes]
    warm = [f["latency"] for p in passes for f in p[1:]]
    server = [f["server"] for p in passes for f in p[1:] if f["server"] is not None]
    frames = len(passes[0])
    med = float(np.median(totals))
    return {
        "passes": len(passes),
        "frames": frames,
        "pass_seconds": totals,
        "pass_seconds_median": med,
        "fps": frames / med,
        "frame0_seconds_median": float(np.median([p[0]["latency"] for p in passes])),
        "warm_latency_median": float(np.median(warm)),
        "warm_latency_p90": float(np.percentile(warm, 90)),
        "server_seconds_median": float(np.median(server)) if server else None,
        "transport_median": (
            float(np.median([f["latency"] - f["server"] for p in passes for f in p[1:]]))
            if server
            else None
        ),
    }


def bench_streams(url, target, model_id, space, ids, frames, repeat, warmup):
    layout = MarkerLayout.from_vertex_ids(ids)
    ways = {
        "inprocess": lambda fr: fit_inprocess(space, layout, fr),
        "websocket": lambda fr: fit_websocket(url, model_id, ids, fr),
        "grpc": lambda fr: fit_grpc(url, target, model_id, ids, fr),
    }
    names = list(ways)
    for name in names:  # compilation in both processes, first connections
        t0 = time.perf_counter()
        ways[name](frames[:warmup])
        log(f"warm-up {name}: {warmup} frames, {time.perf_counter() - t0:.2f} s")
    passes = {name: [] for name in names}
    for r in range(repeat):
        order = names[r % 3 :] + names[: r % 3]
        for name in order:
            load0 = os.getloadavg()[0]
            p = ways[name](frames)
            passes[name].append(p)
            log(
                json.dumps(
                    {
                        "stream": name,
                        "pass": r,
                        "seconds": sum(f["latency"] for f in p),
                        "frame_latency": [round(f["latency"], 4) for f in p],
                        "load_1min": [load0, os.getloadavg()[0]],
                    }
                )
            )
    out = {name: summarise_stream(passes[name]) for name in names}
    base = out["inprocess"]["pass_seconds_median"]
    ref = np.array([f["alpha"] for f in passes["inprocess"][0]])
    for name in names:
        out[name]["overhead"] = out[name]["pass_seconds_median"] / base - 1
        out[name]["max_alpha_difference"] = max(
            float(np.max(np.abs(np.array([f["alpha"] for f in p]) - ref))) for p in passes[name]
        )
    return out


# --- main ----------------------------------------------------------------------------------------


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--model", default=None, help=".spga to upload (default: the demo model)")
    p.add_argument("--clients", default="1,4,16")
    p.add_argument("--requests", type=int, default=32, help="projection requests per level")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--markers", type=int, default=40)
    p.add_argument("--poses", default=None, help="default 0,3,8 (0,1,3 with fewer than 9 shapes)")
    p.add_argument("--repeat", type=int, default=3, help="timed passes per stream way")
    p.add_argument("--warmup", type=int, default=3, help="frames fitted once before timing")
    p.add_argument("--skip", default="", help="projection and/or streams, comma-separated")
    p.add_argument("--demo-timeout", type=float, default=900.0)
    p.add_argument("--keep-log", default=None, help="copy the server's log here")
    p.add_argument(
        "--tracking",
        type=float,
        default=None,
        metavar="RADIUS",
        help="streams with tracked frames (the sessions' tracking_radius)",
    )
    p.add_argument("--json", action="store_true")
    p.add_argument("--report", default=None, help="print the summary of an earlier --json output")
    args = p.parse_args()
    if args.report:
        report(json.loads(Path(args.report).read_text()))
        return
    skip = set(filter(None, args.skip.split(",")))
    if args.tracking is not None:
        FIT["tracking_radius"] = args.tracking

    out = {
        "command": " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
        "cpus": os.cpu_count(),
        "uptime_before": uptime(),
    }
    log(out["uptime_before"])
    tmp = Path(tempfile.mkdtemp(prefix="bench_service-"))
    server = Serve(tmp / "data", demo=args.model is None)
    try:
        server.start()
        t0 = time.perf_counter()
        if args.model is None:
            model_id = wait_demo(server.url, args.demo_timeout)
            out["demo_wait_seconds"] = time.perf_counter() - t0
            r = httpx.get(f"{server.url}/v1/models/{model_id}/file", timeout=120.0)
            r.raise_for_status()
            model_path = tmp / "demo.spga"
            model_path.write_bytes(r.content)
        else:
            model_path = Path(args.model)
            with open(model_path, "rb") as f:
                r = httpx.post(
                    f"{server.url}/v1/models/upload",
                    files={"file": (model_path.name, f, "application/octet-stream")},
                    timeout=600.0,
                )
            if r.status_code not in (200, 201):
                raise RuntimeError(f"upload: {r.status_code} {r.text[:300]}")
            model_id = r.json()["id"]
        info = httpx.get(f"{server.url}/v1/models/{model_id}", timeout=60.0).json()
        model = load_model(model_path)
        space = ModelSpace(model)
        out["model"] = {
            k: info.get(k) for k in ("id", "name", "n", "vertices", "coarse_vertices", "K", "J")
        }
        log(json.dumps({"model": out["model"]}))
        target = server.grpc_target

        if "projection" not in skip:
            clients = [int(c) for c in args.clients.split(",")]
            out["projection"] = bench_projection(
                server.url, model_id, model.inputs, clients, args.requests
            )
        if "streams" not in skip:
            poses = args.poses or ("0,3,8" if model.n > 8 else "0,1,3")
            truth = motion(
                model.inputs, model.faces, [int(i) for i in poses.split(",")], args.frames
            )
            rng = np.random.default_rng(0)
            ids = rng.choice(model.vertices, args.markers, replace=False)
            frames = MarkerLayout.from_vertex_ids(ids).positions(truth)
            out["streams"] = {
                "markers": args.markers,
                "poses": poses,
                "options": FIT,
                **bench_streams(
                    server.url, target, model_id, space, ids, frames, args.repeat, args.warmup
                ),
            }
        warnings = [ln for ln in server.log().splitlines() if "WARNING" in ln]
        out["server_warnings"] = len(warnings)
        out["server_warning_samples"] = warnings[:5]
    finally:
        server.stop()
        out["uptime_after"] = uptime()
        log(out["uptime_after"])
        if args.keep_log:
            shutil.copy(server.log_path, args.keep_log)
        shutil.rmtree(tmp, ignore_errors=True)

    if args.json:
        print(json.dumps(out))
        return
    report(out)


def report(out: dict) -> None:
    """The summary of a run (`out`: what --json prints)."""
    print(f"command: {out['command']}")
    m = out["model"]
    print(
        f"model {m['name']} ({m['id'][:12]}): n {m['n']}, M {m['vertices']}, coarse "
        f"{m['coarse_vertices']}, K {m['K']}, J {m['J']}; {out['cpus']} cpus"
    )
    print(f"before: {out['uptime_before']}")
    for r in out.get("projection", []):
        if not r["ok"]:
            print(f"projection, {r['clients']} clients: all {r['errors']} requests failed")
            continue
        print(
            f"projection, {r['clients']:2d} clients: {r['requests_per_second']:.2f} req/s "
            f"({r['ok']} ok, {r['errors']} errors, {r['wall_seconds']:.1f} s); latency p50 "
            f"{1e3 * r['p50']:.0f} ms, p90 {1e3 * r['p90']:.0f} ms, p99 {1e3 * r['p99']:.0f} ms; "
            f"server projection {1e3 * r['server_seconds_median']:.0f} ms median"
        )
    if "streams" in out:
        s = out["streams"]
        print(
            f"fit streams: {s['markers']} markers, poses {s['poses']}, {s['inprocess']['frames']} "
            f"frames, {s['inprocess']['passes']} passes each, {s['options']}"
        )
        for name in ("inprocess", "websocket", "grpc"):
            w = s[name]
            extra = ""
            if w["server_seconds_median"] is not None:
                extra = (
                    f"; server fit {1e3 * w['server_seconds_median']:.1f} ms, rest "
                    f"{1e3 * w['transport_median']:.1f} ms (median per warm frame)"
                )
            print(
                f"  {name:9s}: {w['fps']:.2f} frames/s (pass {w['pass_seconds_median']:.2f} s "
                f"median), warm frame {1e3 * w['warm_latency_median']:.1f} ms median, p90 "
                f"{1e3 * w['warm_latency_p90']:.1f} ms, frame 0 "
                f"{1e3 * w['frame0_seconds_median']:.0f} ms; overhead {100 * w['overhead']:+.1f} %; "
                f"max |alpha - in-process| {w['max_alpha_difference']:.1e}{extra}"
            )
    print(f"server warnings: {out['server_warnings']}")
    for ln in out["server_warning_samples"]:
        print(f"  {ln[:200]}")
    print(f"after: {out['uptime_after']}")


if __name__ == "__main__":
    main()
