"""Jobs over HTTP: cancelling a queued and a running build, their event streams, bad job ids."""

from __future__ import annotations

import threading

import httpx
import pytest

from .helpers import assert_problem, read_events, wait_job


def _stream_in_background(client, path):
    events, errors = [], []

    def run():
        try:
            with httpx.Client(base_url=str(client.base_url), timeout=120.0) as c:
                events.extend(read_events(c, path, timeout=120.0))
        except Exception as exc:
            errors.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, events, errors


def test_cancel_queued_and_running_builds(client, dataset, built):
    models_before = client.get("/v1/models").json()["models"]
    body = {"dataset_id": dataset["id"], "K": 2, "J": 1, "coarse_vertices": 120}
    a = client.post("/v1/models", json=body).json()["job_id"]
    b = client.post("/v1/models", json=body).json()["job_id"]  # one worker: b waits behind a
    wait_job(client, a, states={"running"}, timeout=60)
    assert client.get(f"/v1/jobs/{b}").json()["state"] == "queued"
    ta, events_a, errors_a = _stream_in_background(client, f"/v1/jobs/{a}/events")
    tb, events_b, errors_b = _stream_in_background(client, f"/v1/jobs/{b}/events")

    # a queued job is cancelled at once
    r = client.delete(f"/v1/jobs/{b}")
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "cancelled" and "before it started" in r.json()["error"]

    # a running one is asked to stop, and stops at its next progress report
    r = client.delete(f"/v1/jobs/{a}")
    assert r.status_code == 202, r.text
    assert r.json()["state"] == "running" and r.json()["cancel_requested"] is True
    final = wait_job(client, a, timeout=60)
    assert final["state"] == "cancelled" and final["error"] == "cancelled by request"
    assert final["model_id"] is None and final["finished"]

    for t, events, errors, job in ((ta, events_a, errors_a, a), (tb, events_b, errors_b, b)):
        t.join(30)
        assert not errors, errors
        assert events and events[-1][0] == "end", events
        assert events[-1][1]["state"] == "cancelled" and events[-1][1]["id"] == job

    # cancelling again: the job has ended
    assert_problem(client.delete(f"/v1/jobs/{a}"), 409, "already cancelled")
    cancelled = client.get("/v1/jobs?state=cancelled").json()["jobs"]
    assert {a, b} <= {j["id"] for j in cancelled}
    assert client.get("/v1/models").json()["models"] == models_before  # no model from either
    # the worker is free again: the listing still answers and the server is healthy
    assert client.get("/healthz").status_code == 200


def test_cancel_a_finished_job_is_a_conflict(client, built):
    assert_problem(client.delete(f"/v1/jobs/{built['job']['id']}"), 409, "already succeeded")


def test_job_listing(client, built):
    jobs = client.get("/v1/jobs").json()["jobs"]
    assert built["job"]["id"] in [j["id"] for j in jobs]
    created = [j["created"] for j in jobs]
    assert created == sorted(created, reverse=True)  # newest first
    assert len(client.get("/v1/jobs?limit=1").json()["jobs"]) == 1
    done = client.get("/v1/jobs?state=succeeded&kind=build").json()["jobs"]
    assert all(j["state"] == "succeeded" for j in done)
    assert_problem(client.get("/v1/jobs?state=finished"), 422, "state")
    assert_problem(client.get("/v1/jobs?limit=0"), 422, "limit")


@pytest.mark.parametrize(
    "ref, status",
    [("0" * 32, 404), ("nope", 422), ("%2e%2e", 422), ("..%2F..%2Fjobs", 404)],
)
def test_unknown_and_malformed_job_ids(client, ref, status):
    for method, suffix in (("GET", ""), ("DELETE", ""), ("GET", "/events")):
        r = client.request(method, f"/v1/jobs/{ref}{suffix}")
        assert r.status_code == status, (method, suffix, r.text)
        assert r.json()["detail"]
