"""The OpenAPI document is the contract (issue 27, item 2): schemathesis, every check, against a
real server seeded with a dataset, a model and a fit session with frames.

Two servers: one with API keys (the runs send an admin key), one without keys on loopback, whose
document declares no bearer requirement. schemathesis runs all four phases (examples, coverage,
fuzzing, stateful); the seeded ids are offered for the path parameters half of the time (a
dictionary), so the deep routes are reached as well as their 404s, and DELETE is given ids of
nothing until the stateful phase, which follows the document's links (`service/openapi_links.py`)
from listings and creations to the resources' routes, deletions and use-after-free included.
Zero failures are allowed, and the stateful phase must cover links.

`positive_data_acceptance` (a schema-valid request must not get a 4xx other than 401, 403, 404,
409) is told, per operation below, of the statuses that depend on what the document cannot say:
the model's or session's sizes, a file's content. Every other check runs everywhere.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from .helpers import tube_files
from .test_service_fits import layout_ids, motion, new_session

ADMIN_KEY = "schemathesis-admin-0001"
#: Examples per operation and phase: enough to cross every documented status, short for CI.
MAX_EXAMPLES = 8
#: Scenarios of the stateful phase (chains of calls along the document's links).
STATEFUL_EXAMPLES = 60

#: (method, path) -> (statuses a schema-valid request may also get, why the document cannot rule
#: them out).
MODEL_DEPENDENT: dict[tuple[str, str], tuple[list[int], str]] = {
    ("POST", "/v1/datasets"): ([422], "the files must be meshes of one connectivity"),
    ("POST", "/v1/models"): ([422], "J must be below the dataset's size; K, J, n together"),
    ("POST", "/v1/models/upload"): ([422], "the file must be a shellpga model file"),
    ("GET", "/v1/models/{model_id}/mean"): ([406], "the Accept header must name a mesh format"),
    ("GET", "/v1/models/{model_id}/variations/{j}"): (
        [406, 422],
        "j must lie in 1..J of the model; the Accept header must name a mesh format",
    ),
    ("POST", "/v1/models/{model_id}/project"): ([422], "the mesh must have the model's vertices"),
    ("POST", "/v1/models/{model_id}/reconstruct"): (
        [406, 422],
        "alpha must have the model's 2J entries; the Accept header must name a mesh format",
    ),
    ("POST", "/v1/models/{model_id}/edit"): ([422], "handle ids must index the model's vertices"),
    ("GET", "/v1/datasets/{dataset_id}/meshes/{index}"): (
        [406, 422],
        "index must be below the dataset's size; the Accept header must name a mesh format",
    ),
    ("POST", "/v1/fits"): ([422], "marker ids must index the model's vertices"),
    ("POST", "/v1/fits/{session_id}/frames"): ([422], "each frame must hold the session's L"),
    ("POST", "/v1/fits/{session_id}/recording"): ([422], "the file must be a marker recording"),
    ("GET", "/v1/fits/{session_id}/frames"): ([422], "the range must lie in the session's frames"),
    ("GET", "/v1/fits/{session_id}/markers"): ([422], "the range must lie in the session's frames"),
    ("GET", "/v1/fits/{session_id}/frames/{k}/mesh"): (
        [406, 422],
        "k must be one of the session's frames; the Accept header must name a mesh format",
    ),
}


def _toml_string(value: str) -> str:
    return json.dumps(value)  # a JSON string is a TOML basic string


def write_config(path: Path, ids: dict[str, list[str]], headers: dict[str, str]) -> Path:
    """schemathesis.toml: the seeded ids as dictionaries of the path parameters, the operations'
    model-dependent statuses, the headers."""
    lines = [f"generation.max-examples = {MAX_EXAMPLES}", "request-timeout = 120"]
    lines += [f"phases.stateful.generation.max-examples = {STATEFUL_EXAMPLES}"]
    if headers:
        pairs = ", ".join(f"{_toml_string(k)} = {_toml_string(v)}" for k, v in headers.items())
        lines.append(f"headers = {{ {pairs} }}")
    for name, values in ids.items():
        lines += [f"[dictionaries.{name}]", f"values = [{', '.join(map(_toml_string, values))}]"]
    lines.append("[parameters]")
    for name in ids:
        lines.append(f'"path.{name}" = {{ dictionary = "{name}", probability = 0.5 }}')
    # DELETE takes ids of nothing, so the seeded resources outlive the phases before the
    # stateful one (which deletes through its links, and checks use-after-free)
    nothing = {"dataset_id": "0" * 32, "model_id": "0" * 64, "session_id": "0" * 32}
    nothing["job_id"] = "0" * 32
    pairs = ", ".join(f'"path.{k}" = {_toml_string(v)}' for k, v in nothing.items())
    lines += ["[[operations]]", 'include-method = "DELETE"', f"parameters = {{ {pairs} }}"]
    for (method, route), (statuses, _why) in MODEL_DEPENDENT.items():
        allowed = ["2xx", "3xx", 401, 403, 404, 409, *statuses]
        lines += [
            "[[operations]]",  # (include-method and include-path would match either)
            f"include-name = {_toml_string(f'{method} {route}')}",
            f"checks.positive_data_acceptance.expected-statuses = {json.dumps(allowed)}",
        ]
    path.write_text("\n".join(lines) + "\n")
    return path


def seed(srv, tube_model_file: bytes, headers: dict[str, str]) -> dict[str, list[str]]:
    """A dataset, the session's model, a fit session with two frames and a finished job (the
    recording's): their ids, by path parameter."""
    c = srv.client
    c.headers.update(headers)
    ds = c.post("/v1/datasets", files=tube_files()[:3], data={"name": "fuzzed"})
    assert ds.status_code == 201, ds.text
    up = c.post("/v1/models/upload", files={"file": ("tubes.spga", tube_model_file)})
    assert up.status_code == 201, up.text
    model_id = up.json()["id"]
    ids = layout_ids(seed=21)
    sid = new_session(c, model_id, ids)["id"]
    r = c.post(f"/v1/fits/{sid}/frames", json={"frames": motion(2, ids, seed=21).tolist()})
    assert r.status_code == 200, r.text
    jobs = c.get("/v1/jobs").json()["jobs"]
    return {
        "dataset_id": [ds.json()["id"], "fuzzed"],
        "model_id": [model_id, up.json()["name"]],
        "session_id": [sid],
        "job_id": [j["id"] for j in jobs][:3] or ["0" * 32],
    }


@pytest.fixture(scope="module", params=["keys", "loopback"])
def fuzzed(request, make_server, tube_model_file, tmp_path_factory):
    """(server, schemathesis config, headers): a seeded server with keys (the runs send the
    admin key) or without (loopback)."""
    if request.param == "keys":
        srv = make_server("fuzz-keys", SHELLPGA_API_KEYS=f"{ADMIN_KEY}:admin")
        headers = {"Authorization": f"Bearer {ADMIN_KEY}"}
    else:
        srv = make_server("fuzz-loopback")
        headers = {}
    ids = seed(srv, tube_model_file, headers)
    config = write_config(tmp_path_factory.mktemp("st") / "schemathesis.toml", ids, headers)
    yield srv, config, request.param
    srv.stop()


def test_the_server_keeps_the_openapi_contract(fuzzed):
    srv, config, mode = fuzzed
    document = srv.client.get("/openapi.json").json()
    assert ("HTTPBearer" in json.dumps(document)) == (mode == "keys")
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "schemathesis.cli",
            "--config-file",
            str(config),
            "run",
            f"{srv.url}/openapi.json",
            "--checks",
            "all",
            "--workers",
            "1",
            "--seed",
            "1",
            "--no-color",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=config.parent,
    )
    out = run.stdout + run.stderr
    import os

    if os.environ.get("ST_DUMP"):
        Path(os.environ["ST_DUMP"]).with_suffix(f".{mode}.txt").write_text(out)
    assert run.returncode == 0, out[-12000:]
    assert "No failures" in out or " passed" in out, out[-3000:]
    covered = re.search(r"API Links:\s+(\d+) covered", out)
    assert covered and int(covered.group(1)) > 0, out[-6000:]  # the stateful phase chained calls
    assert srv.alive() and srv.client.get("/readyz").status_code == 200
    assert ADMIN_KEY not in srv.log()  # sent with every request, fuzzed headers and all
