"""The service under a mixed load, measured with locust: 16 users for 5 minutes while builds run.

    .venv/bin/pip install -e ".[load]"          # locust
    .venv/bin/python benchmarks/bench_load.py [--users 16] [--minutes 5] [--json out.json]

A real `shellpga serve` (benchmarks/bench_service.py's `Serve`: free loopback ports, a temporary
data folder, the demo tube model built at its first start). Meanwhile a build job of the demo
dataset runs at all times (a new one is queued when the last ends), and `--users` locust users
(FastHttpUser, `--wait` seconds between tasks) mix, by weight:

    3  GET  /v1/models                          the listing
    2  GET  /v1/models/{id}/mean                a mesh download (PLY)
    3  POST /v1/models/{id}/project             a training tube, JSON vertices
    3  POST /v1/models/{id}/reconstruct         random (alpha, rho) inside the model's range
    1  WS   /v1/fits/{id}/stream                a session of 10 marker frames, one in flight

Per route: requests, failures, 503 overloaded answers (the admission of solves refusing work it
cannot start: back-pressure, not errors), latency p50 / p95 / p99 of the answered requests. The
server's peak resident memory (VmHWM) and the machine's load are printed at the end.
"""

from __future__ import annotations

import locust  # noqa: F401  (first: gevent patches the standard library before anything else)

# isort: split
import argparse
import json
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

import gevent
import httpx
import numpy as np
from locust import FastHttpUser, between, events, task
from locust.env import Environment
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import Serve, log, uptime, wait_demo  # noqa: E402

#: What the users share: the server, the model and its data (set in `main`).
STATE: dict = {}
#: Back-pressure answers per route (503 overloaded), counted beside locust's statistics.
OVERLOADED: dict[str, int] = {}


def _overloaded(response, name: str) -> bool:
    if response.status_code == 503 and b"overloaded" in (response.content or b""):
        OVERLOADED[name] = OVERLOADED.get(name, 0) + 1
        return True
    return False


class ModelUser(FastHttpUser):
    wait_time = between(0.1, 0.5)

    def _check(self, response, name: str) -> None:
        if response.status_code < 400:
            response.success()
        elif _overloaded(response, name):
            response.success()  # deliberate back-pressure
        else:
            response.failure(f"{response.status_code}: {response.text[:200]}")

    @task(3)
    def listing(self):
        with self.client.get("/v1/models", name="GET /v1/models", catch_response=True) as r:
            self._check(r, "GET /v1/models")

    @task(2)
    def mean(self):
        name = "GET /v1/models/{id}/mean"
        path = f"/v1/models/{STATE['model']}/mean?format=ply"
        with self.client.get(path, name=name, catch_response=True) as r:
            self._check(r, name)

    @task(3)
    def project(self):
        name = "POST /v1/models/{id}/project"
        body = random.choice(STATE["bodies"])
        path = f"/v1/models/{STATE['model']}/project"
        with self.client.post(
            path, data=body, headers={"content-type": "application/json"}, name=name,
            catch_response=True,
        ) as r:  # fmt: skip
            self._check(r, name)

    @task(3)
    def reconstruct(self):
        name = "POST /v1/models/{id}/reconstruct"
        alpha = np.random.default_rng().dirichlet(np.ones(2 * STATE["J"] + 1))[:-1] * 0.8
        body = {"alpha": alpha.tolist(), "rho": 1.0}
        path = f"/v1/models/{STATE['model']}/reconstruct?format=json"
        with self.client.post(path, json=body, name=name, catch_response=True) as r:
            self._check(r, name)

    @task(1)
    def stream(self):
        name = "WS /v1/fits/{id}/stream (10 frames)"
        start = time.perf_counter()
        try:
            r = httpx.post(
                STATE["url"] + "/v1/fits",
                json={"model_id": STATE["model"], "layout": {"vertex_ids": STATE["ids"]}},
                timeout=120,
            )
            r.raise_for_status()
            sid = r.json()["id"]
            url = STATE["url"].replace("http", "ws", 1) + f"/v1/fits/{sid}/stream"
            with connect(url, open_timeout=60) as ws:
                for x in STATE["frames"]:
                    ws.send(np.ascontiguousarray(x, dtype="<f8").tobytes())
                    reply = json.loads(ws.recv(timeout=300))
                    if "error" in reply:
                        raise RuntimeError(f"frame refused: {reply}")
        except Exception as exc:  # reported as this request's failure
            events.request.fire(
                request_type="WS", name=name, response_time=(time.perf_counter() - start) * 1e3,
                response_length=0, exception=exc, context={},
            )  # fmt: skip
            return
        events.request.fire(
            request_type="WS", name=name, response_time=(time.perf_counter() - start) * 1e3,
            response_length=0, exception=None, context={},
        )  # fmt: skip


def keep_a_build_running(url: str, dataset: str, stop: threading.Event, done: list) -> None:
    """Queue a build of the demo dataset whenever none is running, until `stop`."""
    body = {"dataset_id": dataset, "K": 2, "J": 2, "coarse_vertices": 120, "name": "load-build"}
    with httpx.Client(base_url=url, timeout=120) as c:
        while not stop.is_set():
            r = c.post("/v1/models", json=body)
            if r.status_code != 202:
                log(f"build refused: {r.status_code} {r.text[:200]}")
                return
            job = r.json()["job_id"]
            while not stop.is_set():
                state = c.get(f"/v1/jobs/{job}").json()["state"]
                if state not in ("queued", "running"):
                    done.append(state)
                    break
                stop.wait(1.0)


def peak_memory_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--users", type=int, default=16)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)

    log(f"load before: {uptime()}")
    with tempfile.TemporaryDirectory() as tmp:
        serve = Serve(Path(tmp) / "data", demo=True).start()
        try:
            model = wait_demo(serve.url, 600)
            info = httpx.get(f"{serve.url}/v1/models/{model}", timeout=30).json()
            dataset = "demo-tubes"
            n = httpx.get(f"{serve.url}/v1/datasets/{dataset}", timeout=30).json()["n"]
            shapes = [
                httpx.get(
                    f"{serve.url}/v1/datasets/{dataset}/meshes/{i}", params={"format": "json"},
                    timeout=30,
                ).json()["vertices"]
                for i in range(n)
            ]  # fmt: skip
            rng = np.random.default_rng(0)
            ids = sorted(rng.choice(len(shapes[0]), 24, replace=False).tolist())
            frames = [np.asarray(shapes[k % n])[ids] for k in range(10)]
            STATE.update(
                url=serve.url, model=model, J=int(info["J"]), ids=ids, frames=frames,
                bodies=[json.dumps({"vertices": s}) for s in shapes],
            )  # fmt: skip
            # one of each first, outside the figures: the server's kernels compile
            httpx.post(f"{serve.url}/v1/models/{model}/project", content=STATE["bodies"][0],
                       headers={"content-type": "application/json"}, timeout=600)  # fmt: skip

            stop, builds = threading.Event(), []
            builder = threading.Thread(
                target=keep_a_build_running, args=(serve.url, dataset, stop, builds), daemon=True
            )
            builder.start()
            env = Environment(user_classes=[ModelUser], host=serve.url, events=events)
            runner = env.create_local_runner()
            runner.start(args.users, spawn_rate=args.users)
            log(f"{args.users} users for {args.minutes:g} min, a build running throughout")
            gevent.sleep(args.minutes * 60)
            runner.quit()
            stop.set()
            builder.join(120)
            peak = peak_memory_mb(serve.proc.pid)
        finally:
            serve.stop()

    rows = []
    for entry in sorted(env.stats.entries.values(), key=lambda e: e.name):
        answered = entry.num_requests
        rows.append(
            {
                "route": entry.name,
                "requests": answered,
                "failures": entry.num_failures,
                "overloaded": OVERLOADED.get(entry.name, 0),
                "p50_ms": entry.get_response_time_percentile(0.50),
                "p95_ms": entry.get_response_time_percentile(0.95),
                "p99_ms": entry.get_response_time_percentile(0.99),
                "per_s": answered / (args.minutes * 60),
            }
        )
    errors = [{"error": str(e.error), "count": e.occurrences} for e in env.stats.errors.values()]
    result = {
        "users": args.users,
        "minutes": args.minutes,
        "routes": rows,
        "errors": errors,
        "builds_finished": builds,
        "server_peak_mb": peak,
        "load_after": uptime(),
    }
    print("| route | requests | failures | 503 overloaded | per s | p50 ms | p95 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['route']} | {r['requests']} | {r['failures']} | {r['overloaded']} | "
            f"{r['per_s']:.1f} | {r['p50_ms']:.0f} | {r['p95_ms']:.0f} | {r['p99_ms']:.0f} |"
        )
    states = {state: builds.count(state) for state in sorted(set(builds))}
    print(f"errors: {errors or 'none'}; builds finished: {states}; server peak {peak:.0f} MB")
    log(f"load after: {result['load_after']}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 1 if any(r["failures"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
