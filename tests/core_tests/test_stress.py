"""Watchdog: many compile-and-run cycles of the ShellEnergy kernels must never stall.

Background: jax 0.10.2 was seen to hang intermittently inside `block_until_ready` on this machine
type; the project pins jax 0.6.2, which never did. This test keeps watching for it. The kernels run
in a child process that prints a heartbeat before and after every call; the parent waits for each
cycle with a timeout, so a stall fails the test (naming the cycle and the call) instead of hanging
the test session.

Every cycle uses a freshly perturbed grid mesh of a new size and clears JAX's in-memory caches
(`jax.clear_caches`) and the kernels' executables (`element_kernels.clear_executables`), so every kernel is traced and compiled again (the element kernels do not
depend on the mesh, and the persistent compilation cache is switched off in the child), then
run a few times. Knobs (environment): SHELLPGA_STRESS_CYCLES (default 12: about 70 s, the suite's budget
is 20 minutes; raise it to watch longer), SHELLPGA_STRESS_CYCLE_TIMEOUT
(seconds per cycle, default 60), SHELLPGA_STRESS_BUDGET (seconds for the child, default 150: on a
slow machine it stops starting new cycles when that is spent, and the test needs at least
SHELLPGA_STRESS_MIN_CYCLES, default 3, to pass; beside the other test worker on two cores a
cycle took 20-35 s). A cycle past its timeout counts as a stall only when the child has neither
computed nor paged meanwhile (a hang waits; a compile on a loaded or memory-starved machine
computes or faults its pages back in, and gets more time); the failure then shows the child's
state, the machine's free memory and the child's Python stacks. The test starts first in a
parallel run (mark `early`), before the suite's servers and workers fill the memory.
The whole test is bounded by budget + three cycle timeouts (5.5 minutes by default), and a
child still computing then by three times that (a memory-starved machine at the suite's end).
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import pytest

CYCLES = int(os.environ.get("SHELLPGA_STRESS_CYCLES", "12"))
CYCLE_TIMEOUT = float(os.environ.get("SHELLPGA_STRESS_CYCLE_TIMEOUT", "60"))
BUDGET = float(os.environ.get("SHELLPGA_STRESS_BUDGET", "150"))
MIN_CYCLES = min(CYCLES, int(os.environ.get("SHELLPGA_STRESS_MIN_CYCLES", "3")))
IMPORT_TIMEOUT = 120.0
RUNS_PER_KERNEL = 3

CHILD = textwrap.dedent(
    r"""
    import sys, time

    T0 = time.perf_counter()


    def beat(*words):
        print(*words, f"t={time.perf_counter() - T0:.2f}", flush=True)


    import faulthandler, signal

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the watchdog asks for stacks so
    beat("IMPORT")
    import numpy as np
    import jax
    import jax.numpy as jnp
    from shellpga.core.energy.shell_energy import ShellEnergy
    from shellpga.core.mesh.topology import Topology

    try:  # a kernel jitted here, outside ShellEnergy, to call block_until_ready on directly
        from shellpga.core.energy.shell_energy import bending_element, membrane_element
    except ImportError:
        membrane_element = bending_element = None
    try:  # the kernels' own executables, kept beside JAX's caches
        from shellpga.core.energy.element_kernels import clear_executables
    except ImportError:
        clear_executables = None

    cycles, budget, runs = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
    beat("IMPORTED", f"jax={jax.__version__}", f"backend={jax.default_backend()}")


    def grid(n, rng):
        i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
        v00 = (i * n + j).ravel()
        v01, v10, v11 = v00 + 1, v00 + n, v00 + n + 1
        faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
        x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
        s = np.stack([x.ravel(), y.ravel(), 0.05 * rng.normal(size=n * n)], axis=1)
        t = s + 0.01 * rng.normal(size=s.shape)
        t[:, 2] += 0.3 * (s[:, 0] - 0.5) ** 2
        return s, t, Topology.from_faces(faces, n * n)


    if membrane_element is not None:

        @jax.jit
        def direct_energy(s, t, faces, hinges):
            mem = jax.vmap(membrane_element, in_axes=(0, 0, None, None))
            mem = mem(s[faces], t[faces], 1.0, 1.0)
            bend = jax.vmap(bending_element)(s[hinges], t[hinges])
            return jnp.sum(mem) + 1e-3 * jnp.sum(bend)


    rng = np.random.default_rng(2024)
    hessians = [("22",), ("12",), ("11",)]
    done = 0
    durations = []
    for k in range(cycles):
        elapsed = time.perf_counter() - T0
        if k > 0 and elapsed + 1.5 * max(durations) > budget:
            beat("BUDGET", f"cycle={k}", "stopping early")
            break
        n = 4 + k  # a new size every cycle, and the caches cleared: every kernel recompiles
        jax.clear_caches()
        if clear_executables is not None:
            clear_executables()
        c0 = time.perf_counter()
        beat("START", f"cycle={k}", f"n_vertices={n * n}")
        s, t, topology = grid(n, rng)
        W = ShellEnergy(topology)

        def check(name, value):
            value = np.asarray(value)
            assert np.all(np.isfinite(value)), f"cycle {k}: {name} not finite"
            return value

        calls = [
            ("energy", lambda: W.energy(s, t)),
            ("grad1", lambda: W.grad1(s, t)),
            ("grad2", lambda: W.grad2(s, t)),
        ]
        if k % 3 == 0:  # Hessians (slow to compile) every third cycle, one block in turn
            which = hessians[(k // 3) % len(hessians)]
            calls += [
                ("energy_parts", lambda: W.energy_parts(s, t)),
                ("hessian_blocks" + which[0], lambda: W.hessian_blocks(s, t, which=which)[0]),
                ("hess" + which[0], lambda: getattr(W, "hess" + which[0])(s, t).data),
            ]
        if membrane_element is not None:
            faces, hinges = jnp.asarray(topology.faces), jnp.asarray(topology.hinges)
            sj, tj = jnp.asarray(s), jnp.asarray(t)
            calls.append(
                ("direct_jit", lambda: direct_energy(sj, tj, faces, hinges).block_until_ready())
            )
        values = {}
        for name, fn in calls:
            for r in range(runs):
                beat("CALL", f"cycle={k}", f"name={name}", f"run={r}")
                values[name] = check(name, fn())
                beat("OK", f"cycle={k}", f"name={name}", f"run={r}")
        assert float(values["energy"]) > 0.0
        if "direct_jit" in values:
            e = float(values["energy"])
            rel = abs(float(values["direct_jit"]) - e) / e
            assert rel < 1e-10, f"cycle {k}: direct kernel disagrees with W.energy ({rel:.1e})"
        durations.append(time.perf_counter() - c0)
        done += 1
        beat("END", f"cycle={k}", f"seconds={durations[-1]:.2f}")
    beat("DONE", f"cycles={done}")
    """
)


#: The share of one core a child past its cycle limit must use to count as computing, not hung.
BUSY_SHARE = 0.2
#: A computing child is given more time up to this multiple of the whole-test bound.
ABSOLUTE_BOUND_FACTOR = 3.0


#: Major page faults in a window past the cycle limit that count as progress: a process whose
#: code and data are evicted on a machine out of memory faults them back in (and uses little
#: CPU); a hung one neither computes nor faults.
BUSY_MAJOR_FAULTS = 50


def _usage(pid: int) -> tuple[float, int]:
    """(user + system CPU seconds, major page faults) of process `pid` (all its threads), from
    /proc; zeros where absent."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0, 0
    # Fields after the command: state is 0, majflt 9, utime 11, stime 12.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), int(fields[9])


def _machine_state(pid: int) -> str:
    """The child's scheduler state and resident size, and the machine's available memory."""
    words = []
    try:
        status = dict(
            line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
        )
        words += [f"state {status['State'].strip()}", f"resident {status['VmRSS'].strip()}"]
    except (OSError, KeyError, ValueError):
        words.append("no process state")
    try:
        meminfo = dict(
            line.split(":", 1) for line in Path("/proc/meminfo").read_text().splitlines()
        )
        words.append(f"machine's available memory {meminfo['MemAvailable'].strip()}")
    except (OSError, KeyError, ValueError):
        pass
    return ", ".join(words)


def _stacks(proc, lines: queue.Queue, seconds: float = 3.0) -> list[str]:
    """The child's Python stacks (its faulthandler answers SIGUSR1), as output lines."""
    try:
        proc.send_signal(signal.SIGUSR1)
    except OSError:
        return []
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        line = _next_line(lines, left)
        if line is _NOTHING or line is None:
            break
        out.append(line)
    return out


#: What `_next_line` returns when no line came in time.
_NOTHING = object()


def _next_line(lines: queue.Queue, timeout: float):
    """The child's next output line (None once its output ended), or `_NOTHING` after `timeout`."""
    try:
        return lines.get(timeout=timeout)
    except queue.Empty:
        return _NOTHING


def _reader(stream, lines: queue.Queue):
    for line in iter(stream.readline, ""):
        lines.put(line.rstrip("\n"))
    lines.put(None)


def watch(argv, *, env, cwd, import_timeout, cycle_timeout, total_timeout) -> tuple[int, list[str]]:
    """Run the child `argv` and follow its heartbeat; fail (never hang) when it stalls.

    Returns (completed cycles, output lines). Fails the test when a cycle takes longer than
    `cycle_timeout` without the child making progress in that time: using at least `BUSY_SHARE`
    of a core or faulting in `BUSY_MAJOR_FAULTS` pages (a hang waits; a compile slowed by a
    loaded or memory-starved machine computes or pages and gets another `cycle_timeout`),
    naming the cycle and the call it was in, with the child's state and Python stacks; when the
    whole run exceeds `total_timeout` without progress, or `ABSOLUTE_BOUND_FACTOR` times it in
    any case; or when the child exits non-zero or without its DONE line.
    """
    proc = subprocess.Popen(
        argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(proc.stdout, lines), daemon=True).start()
    history: list[str] = []
    state = {"cycle": "import", "call": "import of jax and shellpga"}
    hard_deadline = time.monotonic() + total_timeout
    deadline = time.monotonic() + import_timeout
    done = None
    busy_marks = (time.monotonic(), *_usage(proc.pid))
    extensions = 0
    # A child that keeps computing is given more time, up to this, so a session never hangs.
    absolute_deadline = time.monotonic() + ABSOLUTE_BOUND_FACTOR * total_timeout
    try:
        while True:
            now = time.monotonic()
            wait = min(deadline, hard_deadline) - now
            computing = False
            if wait <= 0 and now < absolute_deadline:
                # Past a limit: a hang waits (no CPU time), a slow compile on a loaded (or
                # memory-starved) machine computes. Only the first is a stall.
                cpu, faults = _usage(proc.pid)
                share = (cpu - busy_marks[1]) / max(now - busy_marks[0], 1e-9)
                paging = faults - busy_marks[2] >= BUSY_MAJOR_FAULTS
                busy_marks = (now, cpu, faults)
                computing = share >= BUSY_SHARE or paging
                if computing:
                    extensions += 1
                    deadline = max(deadline, now + cycle_timeout)
                    hard_deadline = max(hard_deadline, now + cycle_timeout)
                    continue
            if wait <= 0:
                limit = "the whole-test bound" if now >= hard_deadline else "its time limit"
                why = (
                    f"still computing at the absolute bound ({ABSOLUTE_BOUND_FACTOR * total_timeout:.0f} s)"
                    if now >= absolute_deadline
                    else f"without using the CPU ({share:.0%} of a core) or paging"
                )
                state_now = _machine_state(proc.pid)
                stacks = _stacks(proc, lines)
                pytest.fail(
                    f"stalled: cycle {state['cycle']}, in call {state['call']!r}, exceeded {limit} "
                    f"({cycle_timeout:.0f} s a cycle, {total_timeout:.0f} s in all, "
                    f"{extensions} extensions while it computed), {why}; {state_now}; "
                    "last output:\n"
                    + "\n".join(history[-15:])
                    + "\nPython stacks:\n"
                    + "\n".join(stacks)
                )
            line = _next_line(lines, wait)
            if line is _NOTHING:
                continue
            if line is None:
                break
            history.append(line)
            fields = line.split()
            tag = fields[0] if fields else ""
            words = dict(w.split("=", 1) for w in fields[1:] if "=" in w)
            if tag in ("START", "IMPORTED"):
                busy_marks = (time.monotonic(), *_usage(proc.pid))
            if tag == "START":
                state = {"cycle": words.get("cycle", "?"), "call": "setup"}
                deadline = time.monotonic() + cycle_timeout
            elif tag == "CALL":
                state["call"] = f"{words.get('name')} (run {words.get('run')})"
            elif tag == "IMPORTED":
                state = {"cycle": "before the first", "call": "setup"}
                deadline = time.monotonic() + cycle_timeout
            elif tag == "DONE":
                done = int(words["cycles"])
                state = {"cycle": "after the last", "call": "interpreter exit"}
                deadline = time.monotonic() + 30.0
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    tail = "\n".join(history[-25:])
    if rc != 0 or done is None:
        pytest.fail(f"stress child failed (exit code {rc}); output:\n{tail}")
    return done, history


@pytest.mark.slow
@pytest.mark.early  # a stall is told from a slow machine best while memory is free
def test_kernels_never_stall(tmp_path):
    script = tmp_path / "stress_child.py"
    script.write_text(CHILD)
    env = dict(os.environ)
    env.update(JAX_PLATFORMS="cpu", SHELLPGA_JAX_CACHE="off", PYTHONUNBUFFERED="1")
    done, history = watch(
        [sys.executable, str(script), str(CYCLES), str(BUDGET), str(RUNS_PER_KERNEL)],
        env=env,
        cwd=Path(__file__).resolve().parents[2],
        import_timeout=IMPORT_TIMEOUT,
        cycle_timeout=CYCLE_TIMEOUT,
        total_timeout=BUDGET + 3 * CYCLE_TIMEOUT,
    )
    tail = "\n".join(history[-10:])
    assert done >= MIN_CYCLES, f"only {done} of {CYCLES} cycles within {BUDGET:.0f} s:\n{tail}"
    if done < CYCLES:
        warnings.warn(
            f"stress test ran {done} of {CYCLES} cycles within its {BUDGET:.0f} s budget",
            stacklevel=1,
        )


STALLING_CHILD = """
import faulthandler, signal, time
faulthandler.register(signal.SIGUSR1, all_threads=True)
print("IMPORTED", flush=True)
print("START cycle=0", flush=True)
print("CALL cycle=0 name=energy run=0", flush=True)
print("OK cycle=0 name=energy run=0", flush=True)
print("CALL cycle=0 name=grad2 run=1", flush=True)
time.sleep(120)
"""


def test_watchdog_reports_a_stall(tmp_path):
    """The watchdog itself: a child that stops beating fails the test quickly, naming the call."""
    script = tmp_path / "stall.py"
    script.write_text(STALLING_CHILD)
    started = time.monotonic()
    with pytest.raises(pytest.fail.Exception) as info:
        watch(
            [sys.executable, str(script)],
            env=dict(os.environ),
            cwd=tmp_path,
            import_timeout=30,
            cycle_timeout=1.5,
            total_timeout=60,
        )
    assert time.monotonic() - started < 30
    message = str(info.value)
    assert "cycle 0" in message and "grad2 (run 1)" in message, message
    assert "without using the CPU" in message and "state S" in message, message
    assert "Python stacks:" in message and 'File "' in message.split("Python stacks:")[1], message


BUSY_CHILD = """
import time
print("IMPORTED", flush=True)
print("START cycle=0", flush=True)
print("CALL cycle=0 name=hessian_blocks22 run=0", flush=True)
end = time.process_time() + 4.0
while time.process_time() < end:
    pass
print("OK cycle=0 name=hessian_blocks22 run=0", flush=True)
print("DONE cycles=1", flush=True)
"""


def test_watchdog_gives_a_computing_child_more_time(tmp_path):
    """A call that computes past the cycle timeout (a compile on a loaded machine) is no stall."""
    script = tmp_path / "busy.py"
    script.write_text(BUSY_CHILD)
    done, history = watch(
        [sys.executable, str(script)],
        env=dict(os.environ),
        cwd=tmp_path,
        import_timeout=30,
        cycle_timeout=1.5,
        total_timeout=60,
    )
    assert done == 1 and history[-1] == "DONE cycles=1"


def test_watchdog_reports_a_crash(tmp_path):
    script = tmp_path / "crash.py"
    script.write_text('print("IMPORTED", flush=True)\nraise SystemExit(3)\n')
    with pytest.raises(pytest.fail.Exception, match="exit code 3"):
        watch(
            [sys.executable, str(script)],
            env=dict(os.environ),
            cwd=tmp_path,
            import_timeout=30,
            cycle_timeout=5,
            total_timeout=30,
        )
