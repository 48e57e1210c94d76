"""The web viewer: the static page of `viewer/` (built by esbuild into `service/viewer_static/`,
a generated folder that ships in the package and the Docker image) at `/viewer/`; `/` and
`/viewer` redirect there.

The page needs no key: it is static. Every API call it makes sends the key the user entered
(`Authorization: Bearer`), so it gets exactly the access of that key. Files are served from a
fixed folder by plain name only (no sub-paths), with a Content-Security-Policy that allows this
origin alone: nothing is loaded from elsewhere at run time.

Without a build (npm was missing at bootstrap) the server still runs; `/viewer/` then answers
503 with how to build it.
"""

from __future__ import annotations

import re
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response

from ..ids import NAME_REGEX

#: Where viewer/build.mjs writes the page (gitignored; package data of shellpga.service).
STATIC_DIR = Path(__file__).resolve().parents[1] / "viewer_static"

#: Only this origin: scripts, styles, API calls (fetch) and images.
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",  # revalidated: a rebuilt viewer shows at the next load
}
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
}

NOT_BUILT = """<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>shellpga viewer: not built</title></head><body>
<h1>The viewer was not built</h1>
<p>This server runs without its web viewer: its static files ({folder}) are missing, since npm
was not there when the project was set up. Install Node.js and npm, then run
<code>bash scripts/bootstrap.sh</code> (or <code>cd viewer &amp;&amp; npm ci &amp;&amp; npm run
build</code>) and reload this page. The API itself works: see <a href="/docs">/docs</a>.</p>
</body></html>
"""

router = APIRouter(tags=["viewer"], include_in_schema=False)


def viewer_built(folder: Path | None = None) -> bool:
    return ((folder or STATIC_DIR) / "index.html").is_file()


@router.get("/")
def root() -> RedirectResponse:
    return RedirectResponse("/viewer/", status_code=307)


@router.get("/viewer")
def viewer_redirect() -> RedirectResponse:
    return RedirectResponse("/viewer/", status_code=307)


@router.get("/viewer/")
def viewer_index() -> Response:
    return viewer_file("index.html")


@router.get("/viewer/{name}")
def viewer_file(name: str) -> Response:
    if not viewer_built():
        return HTMLResponse(NOT_BUILT.format(folder=STATIC_DIR), status_code=503)
    # plain names of files in the folder only (NAME_REGEX: no separator, no leading dot)
    path = STATIC_DIR / name
    if not re.fullmatch(NAME_REGEX, name) or path.suffix not in MEDIA_TYPES or not path.is_file():
        return HTMLResponse("<!doctype html><title>404</title><p>No such file.</p>", 404)
    return FileResponse(path, media_type=MEDIA_TYPES[path.suffix], headers=HEADERS)
