"""One router per resource. Each module exposes `router` (an APIRouter) and may expose
`setup(services)`, called at start before jobs are recovered (register job kinds there).

`app.py` includes health, datasets, jobs and models, and `projection` and `fits` as soon as
`service/routers/projection.py` / `fits.py` exist. What such a router builds on:

- models: `registry: ModelRegistry = Depends(get_registry)`; `registry.get(model_id)` is the
  loaded `shellpga.core.ModelSpace` (an id or a unique name; NotFound / InvalidId / Conflict
  become 404 / 422 / 409 by themselves);
- the database: `db: Session = Depends(get_db)` (commit what you change), the tables
  `FitSessionRow` and `FitFrameRow` of `service/db.py`; ids from `store.new_id()`, checked with
  `ids.check_id(value, "fit session")`;
- access: `dependencies=[Depends(require(Scope.fit))]`, on WebSocket routes
  `Depends(require_websocket(Scope.fit))` (`service/security.py`);
- limits: `services.settings.max_markers`, `max_frame_bytes` (also uvicorn's ws_max_size),
  `max_batch_frames`; request bodies are already capped at `max_upload_bytes`;
- metrics: `metrics.frames_fitted.labels(transport).inc()`, `metrics.fit_seconds.labels(
  transport).observe(s)`, `metrics.fit_sessions_open.inc() / .dec()`,
  `metrics.model_op_seconds.labels("project" | "reconstruct" | "edit").observe(s)`;
- errors: raise core's errors (MarkerError, ParameterError, SolverError, ...) or
  `service.errors` classes; they become Problem responses;
- meshes: `meshes.read_mesh_uploads` for uploaded files, `meshes.negotiate` +
  `meshes.mesh_response` for mesh answers;
- jobs (a recorded marker file fitted in the background): in `setup(services)`,
  `services.jobs.register("fit_file", runner)`, then `services.jobs.submit("fit_file", params)`;
  the runner gets a `JobContext` (`ctx.progress(stage, fraction)` also stops it on cancel).
"""
