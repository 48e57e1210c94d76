"""The examples of README.md and clients/python/README.md, run as written against a real
`shellpga serve` with its demo model (issue 25: a first session needs nothing but the README).

An example is a fenced ```bash or ```python block right after an HTML comment
`<!-- example: NAME -->` (optionally `needs=TOOL`: skipped, and said so, when TOOL is not on
PATH). Each document's examples run in its order, in a fresh working folder of its own (which
has `.venv` linked to this interpreter's environment, so `.venv/bin/shellpga` works as in the
repository): its shell blocks in one bash session (`set -euo pipefail`; variables and functions
carry over, as in one terminal), each run of consecutive Python blocks in one Python process with
one namespace (as in one interpreter session). The only rewriting is the server's address: the
examples' ports 8000 (HTTP) and 50051 (gRPC) become the test server's free ports, and
$SHELLPGA_GRPC_TARGET names the latter to the client. A `curl` without -f gets
--fail-with-body, so an HTTP error in any example fails the test. A failure names the example.

One server serves both documents: a fresh data folder, so it builds the demo model at its start
(what a new user meets). The README's examples start as soon as the server answers, while the
demo builds, and its first block waits for the model as the README says (a failed demo build
ends the test at once); the client README's start once the README's are done.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from service_tests.helpers import free_port, server_env

ROOT = Path(__file__).resolve().parents[1]
DOCS = (ROOT / "README.md", ROOT / "clients/python/README.md")

EXAMPLE = re.compile(
    r"^<!-- example: (?P<name>[\w.-]+)(?P<attrs>[^>]*?) -->\n"
    r"```(?P<lang>bash|python)\n(?P<body>.*?)^```$",
    re.M | re.S,
)
FENCE = re.compile(r"^```(?P<lang>bash|python)\n(?P<body>.*?)^```$", re.M | re.S)

#: The examples each document must have, in order (a renamed or dropped one is a decision).
EXPECTED = {
    "README.md": [
        "first-steps",
        "cli",
        "python-core",
        "service",
        "service-use",
        "service-build",
        "grpcurl",
        "grpc-python",
    ],
    "README.md (client)": ["session", "fitting", "grpc-target", "async"],
}
#: The first lines of the shell and Python blocks that are not examples: set-up, the server
#: itself, the CLI synopsis, the cactus (which needs ../shared/data and a long build), installs.
NOT_EXAMPLES = {
    "bash scripts/bootstrap.sh && .venv/bin/shellpga serve",
    "bash scripts/test.sh",
    "shellpga energy A.ply B.ply [--mu 1 --lam 1 --eta 1e-3] [--length-scale auto|L] [--json]",
    ".venv/bin/shellpga build ../shared/data/goast/cactus --K 4 --J 10 --coarse 1000 -o cactus.spga",
    ".venv/bin/shellpga energy ../shared/data/goast/cactus/cactus0.ply "
    "../shared/data/goast/cactus/cactus1.ply --length-scale 1 --json",
    "pip install ./clients/python                 # from the repository",
}

#: How long one document's examples may take (the README's include the demo build: at a cold
#: start on a loaded two-core machine it took 9 minutes).
RUN_TIMEOUT = 2400.0

CURL_WRAPPER = r"""
curl() {  # the examples' curl, failing on any HTTP error (those without -f keep the body shown)
  local a
  for a in "$@"; do
    case "$a" in --fail|--fail-with-body|-f*|-[a-zA-Z]*f*) command curl "$@"; return;; esac
  done
  command curl --fail-with-body "$@"
}
trap 'echo "::: failed: $BASH_COMMAND" >&2' ERR
"""

PYTHON_RUNNER = r"""
import sys, traceback
ns = {"__name__": "__main__"}
for path in sys.argv[1:]:
    name = path.rsplit("/", 1)[-1][4:-3]  # _NN_NAME.py
    print(f"::: example {name}", file=sys.stderr, flush=True)
    code = open(path, encoding="utf-8").read()
    try:
        exec(compile(code, f"<example {name}>", "exec"), ns)
    except BaseException:
        traceback.print_exc()
        print(f"::: failed: example {name}", file=sys.stderr, flush=True)
        sys.exit(1)
"""


def label(doc: Path) -> str:
    return doc.name if doc.parent == ROOT else f"{doc.name} (client)"


def examples(doc: Path) -> list[dict]:
    text = doc.read_text(encoding="utf-8")
    found = []
    for m in EXAMPLE.finditer(text):
        needs = re.search(r"needs=(\S+)", m["attrs"])
        found.append(
            {"name": m["name"], "lang": m["lang"], "body": m["body"], "needs": needs and needs[1]}
        )
    return found


def for_server(code: str, port: int, grpc_port: int) -> str:
    """The examples' addresses pointed at the test server."""
    for host in ("localhost", "127.0.0.1"):
        code = code.replace(f"{host}:8000", f"{host}:{port}")
        code = code.replace(f"{host}:50051", f"{host}:{grpc_port}")
    return code


def test_examples_are_marked():
    """Every shell and Python block of the two documents is a marked example or a known
    non-example, and the examples are the expected ones, in order."""
    for doc in DOCS:
        names = [e["name"] for e in examples(doc)]
        assert names == EXPECTED[label(doc)], (label(doc), names)
        marked = {e["body"] for e in examples(doc)}
        text = doc.read_text(encoding="utf-8")
        for m in FENCE.finditer(text):
            if m["body"] in marked:
                continue
            first = m["body"].splitlines()[0]
            assert first in NOT_EXAMPLES, f"{label(doc)}: unmarked block starting {first!r}"


def _script(doc: Path, work: Path, port: int, grpc_port: int) -> tuple[Path, list[str]]:
    """The document's examples as one bash script (Python runs by the runner); the skipped."""
    lines = ["set -euo pipefail", CURL_WRAPPER]
    skipped, python_run = [], []
    runner = work / "_run_python.py"
    runner.write_text(PYTHON_RUNNER, encoding="utf-8")

    def flush_python():
        if python_run:
            lines.append(f'"{sys.executable}" _run_python.py ' + " ".join(python_run))
            python_run.clear()

    for k, ex in enumerate(examples(doc)):
        if ex["needs"] and shutil.which(ex["needs"]) is None:
            skipped.append(f"{ex['name']} (needs {ex['needs']})")
            continue
        body = for_server(ex["body"], port, grpc_port)
        if ex["lang"] == "python":
            path = work / f"_{k:02d}_{ex['name']}.py"
            path.write_text(body, encoding="utf-8")
            python_run.append(path.name)
            continue
        flush_python()
        lines += [f"echo '::: example {ex['name']}' >&2", body]
    flush_python()
    script = work / "_examples.sh"
    script.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return script, skipped


class DemoServer:
    """`shellpga serve` on free ports and a fresh data folder, the demo model on."""

    def __init__(self, base: Path):
        self.base = base
        self.port, self.grpc_port = free_port(), free_port()
        self.log = base / "server.log"
        env = server_env(base / "data", {"SHELLPGA_DEMO": "1", "SHELLPGA_LOG_LEVEL": "info"})
        exe = Path(sys.executable).with_name("shellpga")
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "shellpga.cli.main"]
        cmd += ["serve", "--port", str(self.port), "--grpc-port", str(self.grpc_port)]
        cmd += ["--data-dir", str(base / "data")]
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)

    def readiness(self) -> tuple[int, list[str]]:
        """(status of GET /readyz, its "degraded" reasons); (0, []) while it does not answer."""
        if self.proc.poll() is not None:
            raise AssertionError(f"shellpga serve exited: {self.tail()}")
        try:
            r = httpx.get(f"http://127.0.0.1:{self.port}/readyz", timeout=10)
        except httpx.HTTPError:
            return 0, []
        degraded = r.json().get("degraded", []) if r.status_code == 200 else []
        if "demo_failed" in degraded:
            raise AssertionError(f"the demo build failed: {r.text}\n{self.tail()}")
        return r.status_code, degraded

    def wait_answering(self, timeout: float = 300.0) -> float:
        """Seconds until /readyz answers 200 (start-up done; the demo may still be building)."""
        start = time.monotonic()
        while time.monotonic() - start < timeout:
            if self.readiness()[0] == 200:
                return time.monotonic() - start
            time.sleep(1)
        raise AssertionError(f"the server did not answer in {timeout:.0f} s: {self.tail()}")

    def tail(self, n: int = 4000) -> str:
        return self.log.read_text(errors="replace")[-n:]

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _run_document(doc: Path, work: Path, server: DemoServer) -> tuple[float, list[str]]:
    work.mkdir()
    (work / ".venv").symlink_to(Path(sys.prefix), target_is_directory=True)
    script, skipped = _script(doc, work, server.port, server.grpc_port)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SHELLPGA_")}
    env.update(
        JAX_PLATFORMS="cpu",
        SHELLPGA_JAX_CACHE=os.environ.get("SHELLPGA_JAX_CACHE", str(ROOT / ".jax_cache")),
        SHELLPGA_GRPC_TARGET=f"127.0.0.1:{server.grpc_port}",
        PYTHONPATH=str(ROOT / "clients/python"),  # the client as `pip install ./clients/python`
    )
    start = time.monotonic()
    out, err = work / "_stdout.txt", work / "_stderr.txt"
    with open(out, "wb") as o, open(err, "wb") as e:
        proc = subprocess.Popen(["bash", script.name], cwd=work, env=env, stdout=o, stderr=e)
        try:
            while True:  # the server watched meanwhile: a failed demo build ends it
                try:
                    proc.wait(timeout=3)
                    break
                except subprocess.TimeoutExpired:
                    pass
                if time.monotonic() - start > RUN_TIMEOUT:
                    raise AssertionError(f"{label(doc)}: examples ran over {RUN_TIMEOUT:.0f} s")
                server.readiness()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    seconds = time.monotonic() - start
    if proc.returncode != 0:
        stdout, stderr = out.read_text(errors="replace"), err.read_text(errors="replace")
        ran = re.findall(r"::: example (\S+)", stderr)
        failed = ran[-1] if ran else "(before the first example)"
        pytest.fail(
            f"{label(doc)}: example {failed!r} failed (exit {proc.returncode}).\n"
            f"--- stdout (tail)\n{stdout[-4000:]}\n--- stderr (tail)\n{stderr[-6000:]}\n"
            f"--- server log (tail)\n{server.tail()}",
            pytrace=False,
        )
    return seconds, skipped


@pytest.mark.slow
def test_readme_examples_run_against_a_demo_server(tmp_path):
    server = DemoServer(tmp_path)
    try:
        answering = server.wait_answering()
        report = [f"server answering after {answering:.0f} s"]
        for i, doc in enumerate(DOCS):
            seconds, skipped = _run_document(doc, tmp_path / f"work{i}", server)
            report.append(
                f"{label(doc)}: {seconds:.0f} s" + (f", skipped {skipped}" if skipped else "")
            )
        print("; ".join(report))
        assert server.proc.poll() is None, server.tail()
    finally:
        server.stop()


class _NoServer:
    """What `_run_document` needs of a server, for documents that call none but a plain HTTP
    server on `port` (the harness's own checks)."""

    def __init__(self, port: int):
        self.port, self.grpc_port = port, free_port()

    def readiness(self):
        return 200, []

    def tail(self) -> str:
        return ""


@pytest.fixture
def http_404(tmp_path):
    """A plain HTTP server on a free port that answers 404 to everything but /ok."""
    (tmp_path / "www").mkdir()
    (tmp_path / "www" / "ok").write_text("fine")
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"],
        cwd=tmp_path / "www",
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    for _ in range(100):
        try:
            httpx.get(f"http://127.0.0.1:{port}/ok", timeout=1)
            break
        except httpx.HTTPError:
            time.sleep(0.1)
    yield port
    proc.terminate()
    proc.wait()


@pytest.mark.parametrize(
    "broken, lang",
    [
        ("curl -s localhost:8000/missing", "bash"),  # an HTTP error, even without -f
        ("curl -f -o x localhost:8000/missing", "bash"),  # with -f alone
        ("ls no-such-file | cat", "bash"),  # a failure inside a pipe
        ("raise SystemExit(x)", "python"),  # x: a name no earlier block defined
    ],
)
def test_a_broken_example_fails_and_is_named(tmp_path, http_404, broken, lang):
    """The harness on a small document: shell state carries over, Python blocks share a
    namespace, addresses are rewritten, and a broken example fails the test, named."""
    doc = tmp_path / "DOC.md"
    doc.write_text(
        "<!-- example: one -->\n```bash\nN=3\ncurl -s localhost:8000/ok > got.txt\n```\n\n"
        '<!-- example: two -->\n```python\ny = int(open("got.txt").read() == "fine")\n```\n\n'
        "<!-- example: three -->\n```python\nassert y == 1\n```\n\n"
        '<!-- example: four -->\n```bash\ntest "$N" = 3\n```\n\n'
        f"<!-- example: five -->\n```{lang}\n{broken}\n```\n",
        encoding="utf-8",
    )
    with pytest.raises(pytest.fail.Exception) as e:
        _run_document(doc, tmp_path / "work", _NoServer(http_404))
    assert "example 'five' failed" in str(e.value), str(e.value)
    assert (tmp_path / "work" / "got.txt").read_text() == "fine"
    doc.write_text(doc.read_text().split("<!-- example: five")[0], encoding="utf-8")
    shutil.rmtree(tmp_path / "work")
    _run_document(doc, tmp_path / "work", _NoServer(http_404))  # the rest passes
