"""The import contracts of pyproject.toml's [tool.importlinter] (the layers core <- api <- service,
core <- cli with the serve command alone reaching the service, the client standing alone), run by
`lint-imports` as CI runs it (scripts/lint.sh): a broken contract fails the suite too. A copy of
the sources with imports that break the layers shows the contracts are not vacuous."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

CONTRACTS = (
    "Layers: cli, then service, then api, then core",
    "The CLI uses core; only the serve command imports the service",
    "core is a library: no web, database or RPC stack",
    "The client (clients/python) stands alone: no server code, no jax",
    "The server does not import the client",
    "core's subpackages in layers",
    "Outside core, only its public API",
)


def lint_imports(cwd: Path, *paths: Path) -> subprocess.CompletedProcess:
    if not LINT_IMPORTS.exists():
        pytest.fail(f"{LINT_IMPORTS} is missing: install the dev extra (scripts/bootstrap.sh)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(str(p) for p in paths)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--config", str(cwd / "pyproject.toml")],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def contract_lines(output: str) -> dict[str, str]:
    """{contract name prefix: "KEPT" | "BROKEN"} from lint-imports' report (names may wrap)."""
    flat = " ".join(output.split())
    found = {}
    for name in CONTRACTS:
        at = flat.find(name)
        assert at >= 0, f"contract {name!r} not in the report:\n{output}"
        rest = flat[at:]
        kept, broken = rest.find(" KEPT"), rest.find(" BROKEN")
        candidates = [i for i in (kept, broken) if i >= 0]
        assert candidates, output
        found[name] = "KEPT" if min(candidates) == kept else "BROKEN"
    return found


def test_the_import_contracts_hold():
    r = lint_imports(REPO, REPO / "clients" / "python")
    assert r.returncode == 0, r.stdout + r.stderr
    assert set(contract_lines(r.stdout).values()) == {"KEPT"}, r.stdout
    assert f"Contracts: {len(CONTRACTS)} kept, 0 broken." in r.stdout, r.stdout


def test_imports_across_the_layers_break_the_contracts(tmp_path):
    """core importing api, the CLI importing the service outside `serve`, the client importing
    core: each breaks its contract and lint-imports fails."""
    package = tmp_path / "src" / "shellpga"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for layer in ("core", "api", "service", "cli"):  # the links followed: real folders here
        shutil.copytree(REPO / "src" / "shellpga" / layer, package / layer, ignore=ignore)
    # a regular package, found before the installed namespace package's portion
    (package / "__init__.py").write_text("")
    client = tmp_path / "clients" / "python"
    shutil.copytree(
        REPO / "clients" / "python" / "shellpga_client", client / "shellpga_client", ignore=ignore
    )
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    for path, line in (
        (package / "core" / "mesh" / "topology.py", "import shellpga.api.schemas"),
        (package / "cli" / "use_commands.py", "import shellpga.service.settings"),
        (client / "shellpga_client" / "errors.py", "import shellpga.core.errors"),
        (package / "core" / "energy" / "sparsity.py", "import shellpga.core.model.model"),
        (package / "service" / "registry.py", "import shellpga.core.use.projection"),
    ):
        path.write_text(path.read_text() + f"\n{line}  # noqa\n")

    r = lint_imports(tmp_path, tmp_path / "src", client)
    assert r.returncode != 0, r.stdout + r.stderr
    status = contract_lines(r.stdout)
    assert status[CONTRACTS[0]] == "BROKEN", r.stdout
    assert status[CONTRACTS[1]] == "BROKEN", r.stdout
    assert status[CONTRACTS[3]] == "BROKEN", r.stdout
    assert status[CONTRACTS[4]] == "KEPT", r.stdout
    assert status[CONTRACTS[5]] == "BROKEN", r.stdout
    assert status[CONTRACTS[6]] == "BROKEN", r.stdout
    for importer, imported in (
        ("shellpga.core.mesh.topology", "shellpga.api.schemas"),
        ("shellpga.cli.use_commands", "shellpga.service.settings"),
        ("shellpga_client.errors", "shellpga.core.errors"),
        ("shellpga.core.energy.sparsity", "shellpga.core.model.model"),
        ("shellpga.service.registry", "shellpga.core.use.projection"),
    ):
        assert f"{importer} -> {imported}" in r.stdout, r.stdout


def core_imports_outside_the_public_api(path: Path) -> list[str]:
    """The modules of shellpga.core below its public API (shellpga.core, shellpga.core.errors)
    that a file imports."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            continue
        found += [
            n for n in names if n.startswith("shellpga.core.") and n != "shellpga.core.errors"
        ]
    return found


#: Files outside tests/core_tests that reach below the public API, and why.
BELOW_THE_API = {
    # forges model files with valid checksums around edited metadata: the format's own writers
    "tests/service_tests/test_service_models.py": ["shellpga.core.model"],
}


def test_benchmarks_and_tests_outside_core_use_its_public_api():
    """Only core's own unit tests (tests/core_tests) reach below `shellpga.core`; benchmarks and
    the CLI, service and client tests use what a user has (but for `BELOW_THE_API`)."""
    files = sorted((REPO / "benchmarks").rglob("*.py")) + sorted(
        p for p in (REPO / "tests").rglob("*.py") if "core_tests" not in p.parts
    )
    offenders = {
        str(p.relative_to(REPO)): found
        for p in files
        if (found := core_imports_outside_the_public_api(p))
        and found != BELOW_THE_API.get(str(p.relative_to(REPO)))
    }
    assert not offenders, offenders


def test_the_public_api_check_sees_a_submodule_import(tmp_path):
    bench = tmp_path / "bench.py"
    bench.write_text(
        "from shellpga.core.solvers.newton import ReducedSystem\nimport shellpga.core\n"
    )
    assert core_imports_outside_the_public_api(bench) == ["shellpga.core.solvers.newton"]
