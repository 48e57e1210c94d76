"""What a user pays for start-up: `shellpga geodesic` in a fresh process against the same solve
repeated in one process.

    .venv/bin/python benchmarks/bench_cli_startup.py [--pair goast/cactus/cactus0.ply goast/cactus/cactus1.ply]
        [--K 4] [--repeat 3] [--empty-cache] [--coarse N] [--json]

Fresh: the command `shellpga geodesic A B --K K --json -q` run --repeat times, each a new
process (wall time of the whole process; with --empty-cache, SHELLPGA_JAX_CACHE=off, so every
kernel compiles). In-process: the CLI's `main()` with the same arguments called --repeat + 1
times in this process, the first call dropped (it pays tracing and loading). Printed: the
medians and their ratio (the issue's target: within 1.5x with a warm cache, 4x with an empty one).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _data import data_file  # noqa: E402

PAIR = ("goast/cactus/cactus0.ply", "goast/cactus/cactus1.ply")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--pair", nargs=2, default=PAIR, metavar=("A", "B"))
    p.add_argument("--K", type=int, default=4)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--empty-cache", action="store_true")
    p.add_argument(
        "--coarse",
        help="the CLI's --coarse (default: its own, coarse to fine above 2,000 vertices)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    argv = ["geodesic", *(str(data_file(x)) for x in args.pair), "--K", str(args.K)]
    if args.coarse is not None:
        argv += ["--coarse", args.coarse]
    argv += ["--json", "-q"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if args.empty_cache:
        env["SHELLPGA_JAX_CACHE"] = "off"
    exe = Path(sys.executable).parent / "shellpga"
    fresh = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        subprocess.run([str(exe), *argv], env=env, check=True, capture_output=True)
        fresh.append(time.perf_counter() - t0)
        print(f"fresh process: {fresh[-1]:.2f} s", file=sys.stderr, flush=True)

    from shellpga.cli.main import main as cli_main

    inprocess = []
    for i in range(args.repeat + 1):
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
            cli_main(argv)
        if i:
            inprocess.append(time.perf_counter() - t0)
            print(f"in-process: {inprocess[-1]:.2f} s", file=sys.stderr, flush=True)
    out = {
        "pair": list(args.pair),
        "K": args.K,
        "empty_cache": args.empty_cache,
        "fresh_s": statistics.median(fresh),
        "inprocess_s": statistics.median(inprocess),
    }
    out["ratio"] = out["fresh_s"] / out["inprocess_s"]
    if args.json:
        print(json.dumps(out))
        return
    print(
        f"{' -> '.join(args.pair)}, K = {args.K}, cache {'off' if args.empty_cache else 'warm'}: "
        f"fresh process {out['fresh_s']:.2f} s, in-process {out['inprocess_s']:.2f} s, "
        f"ratio {out['ratio']:.2f}"
    )


if __name__ == "__main__":
    main()
