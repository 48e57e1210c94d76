"""shellpga-client: the Python client of the shellpga service (REST, WebSocket, gRPC; no jax).

    from shellpga_client import Client
    with Client("http://127.0.0.1:8000", api_key="...") as c:
        model = c.get_model("demo-tubes")
        p = c.project(model, vertices)          # Projection: alpha, rho, residual, rigid
        for fit in c.stream(session, frames):   # FrameFit per frame, over WebSocket (or "grpc")
            ...

Errors of the server are raised as `ShellPGAError` subclasses (`NotFound`, `InvalidInput`,
`Unauthorized`, `Forbidden`, `TooLarge`, `Conflict`, `ServerError`, ...) with its message.
The gRPC part (`GrpcClient`, `Client.grpc`) is imported at first use.
"""

from __future__ import annotations

from .async_client import AsyncClient
from .client import Client
from .errors import (
    Conflict,
    Forbidden,
    InvalidInput,
    JobFailed,
    NotAcceptable,
    NotFound,
    Overloaded,
    ServerError,
    ShellPGAError,
    Timeout,
    TooLarge,
    Unauthorized,
    Unavailable,
)
from .frames import AsyncFrameStream, FrameStream, alphas
from .meshes import Mesh
from .playback import PlaybackStream, PlayedFrame, PlayedFrames
from .results import (
    Dataset,
    EditResult,
    FitSession,
    FrameFit,
    Job,
    Model,
    Projection,
    Sequence,
)

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "GrpcClient":  # grpcio loads only when gRPC is used
        from .grpc_client import GrpcClient

        return GrpcClient
    raise AttributeError(f"module 'shellpga_client' has no attribute {name!r}")


__all__ = [
    "AsyncClient",
    "AsyncFrameStream",
    "Client",
    "Conflict",
    "Dataset",
    "EditResult",
    "FitSession",
    "Forbidden",
    "FrameFit",
    "FrameStream",
    "GrpcClient",
    "InvalidInput",
    "Job",
    "JobFailed",
    "Mesh",
    "Model",
    "NotAcceptable",
    "NotFound",
    "Overloaded",
    "PlaybackStream",
    "PlayedFrame",
    "PlayedFrames",
    "Projection",
    "Sequence",
    "ServerError",
    "ShellPGAError",
    "Timeout",
    "TooLarge",
    "Unauthorized",
    "Unavailable",
    "alphas",
]
