"""The gRPC server of one app: `shellpga.v1.ShellPGA`, grpc.health.v1 and server reflection.

Why the threaded `grpc.server` and not `grpc.aio`: every RPC runs blocking solves (projection,
fitting under a session lock, database commits), the same calls the REST routes make from
worker threads, so a handler thread per call runs them directly; the request iterator of a
threaded stream pulls one message per `next()`, which is the back-pressure the fit stream needs;
and the server keeps off uvicorn's event loop (uvloop, which grpc.aio does not support).
`grpc_workers` threads serve that many calls at once; further calls are refused at once with
RESOURCE_EXHAUSTED (`maximum_concurrent_rpcs`) rather than queued. Messages over
`max_upload_bytes` are refused with RESOURCE_EXHAUSTED by gRPC itself.

Lifecycle (`service/app.py`'s lifespan): `start()` binds and serves before start-up (health
NOT_SERVING; RPCs answer UNAVAILABLE), `set_serving()` once models are loaded, `stop(grace)`
before shutdown: health NOT_SERVING, new calls refused, running ones given `grace` seconds,
then the handler threads are joined (a frame being fitted is finished and stored).
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from shellpga.api.grpc_stubs import shellpga_pb2 as pb
from shellpga.api.grpc_stubs import shellpga_pb2_grpc as pb_grpc

from ..deps import Services
from .servicer import ShellPGAServicer

log = logging.getLogger("shellpga.service.grpc")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["ShellPGA"].full_name  # "shellpga.v1.ShellPGA"


def bind_address(host: str, port: int) -> str:
    """host:port as gRPC takes it (IPv6 literals bracketed)."""
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"{host}:{port}"


class GrpcServer:
    """One app's gRPC server (see the module docstring)."""

    def __init__(self, services: Services):
        self.services = services
        settings = services.settings
        self.workers = settings.grpc_workers
        self._executor = ThreadPoolExecutor(self.workers, thread_name_prefix="shellpga-grpc")
        self._server = grpc.server(
            self._executor,
            maximum_concurrent_rpcs=self.workers,
            options=[
                # one server per port: without this a second server binds the same port silently
                ("grpc.so_reuseport", 0),
                ("grpc.max_receive_message_length", settings.max_upload_bytes),
                ("grpc.max_send_message_length", -1),
                # a client that vanished without closing its stream is noticed and its call ended
                ("grpc.keepalive_time_ms", 60_000),
                ("grpc.keepalive_timeout_ms", 20_000),
            ],
        )
        pb_grpc.add_ShellPGAServicer_to_server(ShellPGAServicer(services), self._server)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self._server
        )
        self.port: int | None = None

    def _set(self, status: int) -> None:
        for name in ("", SERVICE_NAME):
            self.health.set(name, status)

    def start(self) -> int:
        """Bind and serve (NOT_SERVING until `set_serving`); returns the port bound."""
        settings = self.services.settings
        address = bind_address(settings.host, settings.grpc_port)
        try:
            port = self._server.add_insecure_port(address)
        except RuntimeError as exc:
            raise RuntimeError(
                f"gRPC cannot listen on {address} ({exc}; is the port in use?): set another "
                "port (--grpc-port / SHELLPGA_GRPC_PORT, 0 for a free one) or turn gRPC off "
                "(--no-grpc / SHELLPGA_GRPC_ENABLED=false)"
            ) from None
        self._set(health_pb2.HealthCheckResponse.NOT_SERVING)
        self._server.start()
        self.port = port
        log.info("gRPC listening on %s", bind_address(settings.host, port))
        return port

    def set_serving(self) -> None:
        self._set(health_pb2.HealthCheckResponse.SERVING)

    def stop(self, grace: float) -> None:
        """Stop serving (see the module docstring); returns when the handlers have ended, at most
        `grace` + 30 s after the call (a frame being fitted is finished and stored)."""
        deadline = time.monotonic() + grace + 30.0
        self.health.enter_graceful_shutdown()
        self._server.stop(grace).wait(grace + 5)
        joiner = threading.Thread(
            target=self._executor.shutdown,
            kwargs={"wait": True, "cancel_futures": True},
            daemon=True,
        )
        joiner.start()
        joiner.join(max(deadline - time.monotonic(), 0.0))
        if joiner.is_alive():
            log.warning("gRPC: handler threads still running after shutdown")
        log.info("gRPC stopped")
