"""One router per resource, each module exposing `router` (an APIRouter). Routers do HTTP only:
parse and check the request, call the service layer (`service/operations.py`,
`service/recordings.py`, `Services.fit_sessions`), map the result to its response.

`app.py` includes health, datasets, jobs, models and viewer (static files, no key), and `projection` and `fits` when those
modules exist. What a route builds on:

- `services: Services = Depends(get_services)` (`service/deps.py`): settings, database, store,
  model registry, jobs, metrics, the fit sessions;
- access: `dependencies=[Depends(require(Scope.fit))]`, on WebSocket routes
  `Depends(require_websocket(Scope.fit))` (`service/security.py`);
- limits: `services.settings.max_markers`, `max_frame_bytes` (also uvicorn's ws_max_size),
  `max_batch_frames`; request bodies are already capped at `max_upload_bytes`;
- errors: core's errors (MarkerError, ParameterError, SolverError, ...) or `service.errors`
  classes, raised anywhere below; they become Problem responses;
- meshes: `meshes.read_mesh_uploads` for uploaded files, `meshes.rows_array` for JSON vertex
  rows, `meshes.negotiate` + `meshes.mesh_response` for mesh answers.
"""
