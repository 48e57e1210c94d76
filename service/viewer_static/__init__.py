"""The web viewer's built page (index.html, viewer.js, viewer.css): generated from viewer/ by
scripts/build_viewer.sh (npm ci + esbuild), never committed; served at /viewer by
service/routers/viewer.py. Only this file is a source."""
