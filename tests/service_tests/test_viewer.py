"""The web viewer (/viewer, issue 26) in a real browser: Playwright drives Debian's Chromium
against the session's `shellpga serve` and its model (conftest.py's `server`, `built`), and
checks what a person would: the mesh is drawn, a slider moves it, the compactness plot has J
points, a build started from the page succeeds with its progress shown on the way (and one is
cancelled), a fit session plays back, a dropped mesh is projected, a wrong key shows the error.
Any console error fails a test. Screenshots go to test-artifacts/viewer/ (gitignored).

Chromium comes from apt (`scripts/install_browser.sh`, which scripts/bootstrap.sh runs);
Playwright's own browser download is not used. Where neither Playwright nor a Chromium is
there, or the viewer was not built (no npm), the tests skip and say why.
"""

from __future__ import annotations

import base64
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from shellpga.core import tube_vertices

from .helpers import GRID, REPO, mesh_bytes, tube_shapes, wait_job

sync_api = pytest.importorskip(
    "playwright.sync_api", reason="Playwright (dev extra) is not installed: pip install -e .[dev]"
)

ARTIFACTS = REPO / "test-artifacts" / "viewer"
STATIC = REPO / "service" / "viewer_static" / "index.html"
#: Chromium's flags on this closed network: without the background-networking ones its
#: connections hang; SwiftShader gives WebGL without a GPU.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
LAYOUT = [0, 40, 81, 122, 163, 190]
#: The browser's own report of an answer the test expects to be refused (a wrong key).
REFUSED = "Failed to load resource: the server responded with a status of 401"

#: Background of the 3D views (view3d.js BACKGROUND) and a JS probe of a view's pixels: how many
#: differ from it, and a signature of where they are.
PIXELS = """(sel) => {
  const c = document.querySelector(sel);
  const t = document.createElement("canvas");
  t.width = c.width; t.height = c.height;
  const x = t.getContext("2d");
  x.drawImage(c, 0, 0);
  const d = x.getImageData(0, 0, t.width, t.height).data;
  let n = 0, h = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (Math.abs(d[i] - 233) + Math.abs(d[i + 1] - 236) + Math.abs(d[i + 2] - 239) > 30) {
      n++; h = (h * 31 + i) % 1000000007;
    }
  }
  return {n, h, total: d.length / 4};
}"""


def chromium_path() -> str | None:
    for candidate in (os.environ.get("SHELLPGA_CHROMIUM"), "/usr/bin/chromium"):
        if candidate and Path(candidate).is_file():
            return candidate
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not STATIC.is_file():
        pytest.skip(
            f"the viewer is not built ({STATIC} absent; bash scripts/bootstrap.sh with npm)"
        )
    exe = chromium_path()
    if exe is None:
        pytest.skip("no Chromium: bash scripts/install_browser.sh installs Debian's (apt-get)")
    with sync_api.sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=exe,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1280, "height": 900},
        )
        context.set_default_timeout(60_000)
        yield context
        context.close()


@pytest.fixture
def page(browser, request):
    """A fresh tab (its own sessionStorage) that records console errors; its screenshot is
    saved at the end, and an error on its console fails the test (`page.allowed`: messages
    the test expects)."""
    tab = browser.new_page()
    errors: list[str] = []
    tab.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    tab.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    tab.allowed = ()
    yield tab
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    tab.screenshot(path=str(ARTIFACTS / f"{request.node.name}.png"), full_page=True)
    tab.close()
    unexpected = [e for e in errors if not any(a in e for a in tab.allowed)]
    assert not unexpected, f"console errors: {unexpected}"


def wait_js(page, function: str, arg=None, timeout: float = 60.0):
    """Poll `function` (JS, taking `arg`) until it returns something truthy; that value.
    (Playwright's wait_for_function evaluates through eval, which the page's
    Content-Security-Policy refuses, as it should; page.evaluate is not affected.)"""
    deadline = time.monotonic() + timeout
    while True:
        value = page.evaluate(function, arg)
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {function}"
        time.sleep(0.1)


def open_viewer(page, server, model_id: str | None = None):
    page.goto(server.url + "/viewer/")
    if model_id is not None:
        row = page.locator(f'#models-table tr[data-model-id="{model_id}"]')
        row.get_by_role("button", name="View").click()
        wait_js(
            page,
            "(id) => window.shellpgaViewer.model && window.shellpgaViewer.model.id === id"
            " && document.querySelector('#model-view').dataset.shape === 'mean'",
            model_id,
        )


def test_model_mean_sliders_plots_and_the_mode_row(page, server, built):
    model_id = built["model_id"]
    info = server.client.get(f"/v1/models/{model_id}").json()
    open_viewer(page, server, model_id)
    row = page.locator(f'#models-table tr[data-model-id="{model_id}"]')
    cells = row.locator("td").all_inner_texts()
    assert cells[0] == info["name"] and cells[2:4] == [str(info["n"]), str(info["vertices"])]
    assert cells[5:7] == [str(info["K"]), str(info["J"])] and cells[8].endswith(" s")

    mean = page.evaluate(PIXELS, "#model-view canvas")
    assert mean["n"] > 0.01 * mean["total"], mean  # the mesh is drawn, not only background
    J, n = info["J"], info["n"]
    assert page.locator("#compactness-plot circle.point").count() == J
    assert page.locator("#spectrum-plot circle.point").count() == n
    wait_js(
        page, "(k) => document.querySelectorAll('#mode-row canvas').length === k", 3 * min(J, 3)
    )
    thumb = page.evaluate(PIXELS, "#mode-row canvas")
    assert thumb["n"] > 0.01 * thumb["total"], thumb
    print(f"first render of the mean: {page.evaluate('window.shellpgaViewer.timings')}")

    # the keyboard moves the first mode's slider to its end: beta_1 = 2, beyond p_1
    page.focus("#beta-1")
    page.keyboard.press("End")
    wait_js(
        page,
        "() => { const v = document.querySelector('#model-view');"
        " return v.dataset.level === 'full' && v.dataset.shape.includes('\"rho\":0.5'); }",
    )
    assert page.input_value("#beta-1") == "2"
    moved = page.evaluate(PIXELS, "#model-view canvas")
    assert moved["h"] != mean["h"] and moved["n"] > 0.01 * moved["total"], (mean, moved)
    alpha = page.evaluate("JSON.parse(document.querySelector('#model-view').dataset.shape).alpha")
    assert alpha[J] == pytest.approx(1.0) and sum(alpha) == pytest.approx(1.0)  # p_1, rho 1/2
    page.check("#wireframe")
    page.select_option("#shading", "flat")
    assert page.evaluate(PIXELS, "#model-view canvas")["h"] != moved["h"]

    # phone width: nothing wider than the screen
    page.set_viewport_size({"width": 390, "height": 844})
    page.wait_for_timeout(200)
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth + 1")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "model_at_phone_width.png"), full_page=True)


RECORD_JOBS = """() => {
  window.__seen = [];
  const body = document.querySelector('#jobs-table tbody');
  const note = () => { for (const r of body.rows) window.__seen.push(
      [r.dataset.jobId, r.dataset.state, r.querySelector('td.progress').textContent.trim()]); };
  new MutationObserver(note).observe(body, {childList: true, subtree: true});
}"""


def start_build(page, form) -> str:
    """Click "Start build"; the id of the job row that appears."""
    before = page.evaluate(
        "[...document.querySelectorAll('#jobs-table tr[data-job-id]')].map(r => r.dataset.jobId)"
    )
    form.get_by_role("button", name="Start build").click()
    return wait_js(
        page,
        "(before) => { const r = [...document.querySelectorAll('#jobs-table tr[data-job-id]')]"
        ".find(r => !before.includes(r.dataset.jobId)); return r ? r.dataset.jobId : null; }",
        before,
    )


def test_build_from_the_page_succeeds_with_progress_and_one_is_cancelled(
    page, server, dataset, built
):
    open_viewer(page, server)
    page.wait_for_selector(f'#build-dataset option[value="{dataset["id"]}"]', state="attached")
    page.evaluate(RECORD_JOBS)
    form = page.locator("#build-form")
    form.get_by_label("dataset").select_option(dataset["id"])
    for field, value in (
        ("name", "viewer-build"),
        ("K", "2"),
        ("J", "2"),
        ("coarse_vertices", "120"),
    ):
        form.locator(f'[name="{field}"]').fill(value)
    build_id = start_build(page, form)
    # a second build queues behind it (one build worker), and is cancelled from the page
    form.locator('[name="name"]').fill("viewer-cancelled")
    cancel_id = start_build(page, form)
    page.locator(f'tr[data-job-id="{cancel_id}"]').get_by_role("button", name="Cancel").click()
    page.wait_for_selector(f'tr[data-job-id="{cancel_id}"][data-state="cancelled"]')
    assert page.locator(f'tr[data-job-id="{cancel_id}"] td.error').inner_text().strip()

    page.wait_for_selector(f'tr[data-job-id="{build_id}"][data-state="succeeded"]', timeout=240_000)
    seen = [s for s in page.evaluate("window.__seen") if s[0] == build_id]
    running = {p for _, state, p in seen if state == "running"}
    assert any(p not in ("0%", "100%") for p in running), seen  # progress on the way
    assert page.locator(f'tr[data-job-id="{build_id}"] td.progress').inner_text().strip() == "100%"
    page.wait_for_selector('#models-table td:text-is("viewer-build")')
    job = wait_job(server.client, build_id)
    assert job["state"] == "succeeded" and job["params"]["K"] == 2


@pytest.fixture(scope="module")
def fit_session(client, built):
    """A tracking session on the session model: four frames of markers from the tubes (frames
    near the last exact one are tracked), waited for until every frame is final."""
    shapes, _ = tube_shapes()
    frames = shapes[[0, 0, 1, 3]][:, LAYOUT] + np.array([0, 1e-4, 0, 0])[:, None, None]
    r = client.post(
        "/v1/fits",
        json={
            "model_id": built["model_id"],
            "layout": {"vertex_ids": LAYOUT},
            "gamma": 1,
            "tracking_radius": 0.01,
        },
    )
    assert r.status_code == 201, r.text
    session = r.json()
    r = client.post(f"/v1/fits/{session['id']}/frames", json={"frames": frames.tolist()})
    assert r.status_code == 200, r.text
    deadline = time.monotonic() + 120
    while not client.get(f"/v1/fits/{session['id']}").json()["final"]:
        assert time.monotonic() < deadline, "the session's refits did not finish"
        time.sleep(0.2)
    return client.get(f"/v1/fits/{session['id']}/sequence").json()


def test_fit_playback_advances_frames_with_markers_and_the_timeline(page, server, fit_session):
    open_viewer(page, server)
    sid = fit_session["session_id"]
    page.wait_for_selector(f'#fit-session option[value="{sid}"]', state="attached")
    page.select_option("#fit-session", sid)
    page.fill("#fit-tolerance", "0.001")
    page.get_by_role("button", name="Play").click()
    frame = "document.querySelector('#fit-view').dataset.frame"
    first = wait_js(page, f"() => {frame}")
    wait_js(page, f"(first) => {frame} !== first", first)  # the animation moved on
    text = page.inner_text("#fit-frame")
    assert f"of {len(fit_session['frames'])}" in text and f"{len(LAYOUT)} markers" in text
    assert "as recorded" in text  # the markers the session received, not the model's sites
    assert page.evaluate("() => document.querySelector('#fit-view').dataset.markers") == "recorded"
    assert "marker distance (RMS)" in text
    drawn = page.evaluate(PIXELS, "#fit-view canvas")
    assert drawn["n"] > 0.01 * drawn["total"], drawn
    # the timeline: one mark per frame, tracked frames told apart from exact fits
    marks = page.locator("#timeline-plot circle, #timeline-plot path")
    assert marks.count() == len(fit_session["frames"])
    tracked = page.locator("#timeline-plot path.tracked").count()
    assert tracked == sum(f["tracked"] for f in fit_session["frames"])
    refined = page.locator("#timeline-plot circle.refined").count()  # tracked, then refitted
    assert refined == sum(f["refined"] for f in fit_session["frames"])
    wait_js(
        page,
        "(n) => document.querySelector('#fit-view').dataset.received === String(n)",
        len(fit_session["frames"]),
    )
    page.get_by_role("button", name="Pause").click()


def test_a_dropped_mesh_is_shown_beside_its_projection(page, server, built):
    open_viewer(page, server, built["model_id"])
    _, faces = tube_shapes()
    held_out = tube_vertices(*GRID, bend=0.8, twist=0.1)
    data = base64.b64encode(mesh_bytes(held_out, faces)).decode()
    page.evaluate(
        """(data) => {
          const bytes = Uint8Array.from(atob(data), (c) => c.charCodeAt(0));
          const dt = new DataTransfer();
          dt.items.add(new File([bytes], "held_out.ply"));
          document.querySelector('#drop-zone').dispatchEvent(
            new DragEvent('drop', {dataTransfer: dt, bubbles: true, cancelable: true}));
        }""",
        data,
    )
    page.wait_for_selector('#projection-view[data-projected="held_out.ply"]', timeout=120_000)
    info = page.inner_text("#projection-info")
    assert "alpha [" in info and "rho " in info and "residual W[s, P[s]]" in info
    drawn = page.evaluate(PIXELS, "#projection-view canvas")
    assert drawn["n"] > 0.01 * drawn["total"], drawn


def test_a_wrong_key_shows_the_error_and_the_right_one_is_kept_for_the_tab(page, make_server):
    keyed = make_server("viewer-keys", SHELLPGA_API_KEYS="viewer-read-key:read")
    page.allowed = (REFUSED,)  # the refusals below are the point of the test
    page.goto(keyed.url + "/viewer/")
    page.wait_for_selector("#error:not([hidden])")
    assert "missing API key" in page.inner_text("#error")
    page.get_by_label("API key").fill("not-the-key")
    page.get_by_role("button", name="Use key").click()
    wait_js(page, "() => document.querySelector('#error').textContent.includes('invalid API key')")
    assert "API key refused (401)" in page.inner_text("#error")
    page.get_by_label("API key").fill("viewer-read-key")
    page.keyboard.press("Enter")  # the form submits from the keyboard too
    page.wait_for_selector("#models-table td:has-text('no models yet')")
    assert page.locator("#error").is_hidden()
    page.reload()  # the key is kept for the tab (sessionStorage), never shown again
    wait_js(page, "() => document.querySelector('#status').textContent.includes(\"tab's API key\")")
    assert page.locator("#error").is_hidden() and page.input_value("#api-key") == ""
