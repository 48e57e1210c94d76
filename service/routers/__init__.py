"""One router per resource. Each module exposes `router` (an APIRouter) and may expose
`setup(services)`, called at start before jobs are recovered (to register job kinds)."""
