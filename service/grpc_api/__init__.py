"""gRPC beside REST: the `shellpga.v1.ShellPGA` service of api/shellpga.proto, health checking
(grpc.health.v1) and server reflection, on the REST app's models, fit sessions, keys and database.

- `server.py`: `GrpcServer`, started and stopped by the FastAPI lifespan (`service/app.py`);
- `servicer.py`: the RPCs, built on `service/operations.py` and `service/fitting_sessions.py`;
- `status.py`: API keys from the metadata and errors as gRPC status codes;
- `convert.py`: protobuf messages to arrays and `api.schemas` objects, and back.
"""

from .server import GrpcServer

__all__ = ["GrpcServer"]
