"""OpenAPI links: which response supplies the id that other operations take in their path.

A client (or a fuzzer's stateful phase) follows them from a listing or a creation to the
resource's own routes: `GET /v1/models` -> `GET /v1/models/{model_id}/mean` with model_id from
`$response.body#/models/0/id`, `POST /v1/fits` -> `GET /v1/fits/{session_id}/sequence` with
session_id from `$response.body#/id`, and so on. `add_links` writes them into a generated
document from the table below; every operation whose path takes the parameter is a target.
"""

from __future__ import annotations

#: (method, path, status) of a response -> (path parameter it supplies, JSON pointer in its body).
PRODUCERS: dict[tuple[str, str, str], tuple[str, str]] = {
    ("get", "/v1/datasets", "200"): ("dataset_id", "/datasets/0/id"),
    ("post", "/v1/datasets", "201"): ("dataset_id", "/id"),
    ("get", "/v1/models", "200"): ("model_id", "/models/0/id"),
    ("post", "/v1/models/upload", "201"): ("model_id", "/id"),
    ("post", "/v1/models", "202"): ("job_id", "/job_id"),
    ("get", "/v1/jobs", "200"): ("job_id", "/jobs/0/id"),
    ("get", "/v1/fits", "200"): ("session_id", "/sessions/0/id"),
    ("post", "/v1/fits", "201"): ("session_id", "/id"),
}


def _link_name(method: str, path: str) -> str:
    words = [p.strip("{}") for p in path.split("/") if p and p != "v1"]
    return method.capitalize() + "".join(
        w.replace("_", " ").title().replace(" ", "") for w in words
    )


def add_links(document: dict) -> dict:
    """`document` with the `links` of every producer response in `PRODUCERS` (those it has)."""
    paths = document.get("paths", {})
    for (method, path, status), (parameter, pointer) in PRODUCERS.items():
        response = paths.get(path, {}).get(method, {}).get("responses", {}).get(status)
        if response is None:
            continue
        links = response.setdefault("links", {})
        for target, operations in paths.items():
            if f"{{{parameter}}}" not in target:
                continue
            for target_method, operation in operations.items():
                if "operationId" not in operation:
                    continue
                links[_link_name(target_method, target)] = {
                    "operationId": operation["operationId"],
                    "parameters": {parameter: f"$response.body#{pointer}"},
                    "description": f"{parameter} from this response",
                }
    return document
