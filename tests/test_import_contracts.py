"""The import contracts of pyproject.toml's [tool.importlinter] (the layers core <- api <- service,
core <- cli with the serve command alone reaching the service, the client standing alone), run by
`lint-imports` as CI runs it (scripts/lint.sh): a broken contract fails the suite too. A copy of
the sources with imports that break the layers shows the contracts are not vacuous."""

from __future__ import annotations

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
        (package / "core" / "topology.py", "import shellpga.api.schemas"),
        (package / "cli" / "use_commands.py", "import shellpga.service.settings"),
        (client / "shellpga_client" / "errors.py", "import shellpga.core.errors"),
    ):
        path.write_text(path.read_text() + f"\n{line}  # noqa\n")

    r = lint_imports(tmp_path, tmp_path / "src", client)
    assert r.returncode != 0, r.stdout + r.stderr
    status = contract_lines(r.stdout)
    assert status[CONTRACTS[0]] == "BROKEN", r.stdout
    assert status[CONTRACTS[1]] == "BROKEN", r.stdout
    assert status[CONTRACTS[3]] == "BROKEN", r.stdout
    assert status[CONTRACTS[4]] == "KEPT", r.stdout
    for importer, imported in (
        ("shellpga.core.topology", "shellpga.api.schemas"),
        ("shellpga.cli.use_commands", "shellpga.service.settings"),
        ("shellpga_client.errors", "shellpga.core.errors"),
    ):
        assert f"{importer} -> {imported}" in r.stdout, r.stdout
