"""`shellpga serve`: the HTTP service (FastAPI on uvicorn) and, beside it, the gRPC service
(api/shellpga.proto, port 50051 by default), on embedded defaults or SHELLPGA_*.

Flags override the environment, which overrides the defaults (`shellpga.service.settings`): a
per-user data directory with SQLite, loopback only, and a demo model built at first start.
Also runnable alone: `python -m shellpga.cli.serve_command [--host H] [--port P]`.
"""

from __future__ import annotations

import argparse
import sys

EXIT_CONFIG = 2

#: The help text (the module docstring is for readers of the code).
DESCRIPTION = """\
The HTTP service (REST and WebSocket; interactive documentation at /docs) and, beside it, the
gRPC service (port 50051 by default; --no-grpc turns it off).

Settings: these flags, over the environment variables SHELLPGA_* (SHELLPGA_API_KEYS,
SHELLPGA_DATABASE_URL, ...; the README's "The service" lists them), over the defaults: a per-user
data directory with SQLite, loopback only, and a demo model built at the first start.
GET /readyz answers 503 until start-up is done, then 200 with "status": "ready", or "degraded"
while the demo model is still being built. Exit status 2: a refused configuration (for example a
public --host without SHELLPGA_API_KEYS)."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `serve` on the `shellpga` sub-parser collection."""
    p = subparsers.add_parser(
        "serve",
        help="run the HTTP service (models, builds as jobs, meshes)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(p)
    p.set_defaults(run=cmd_serve)
    return p


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")
    p.add_argument(
        "--data-dir", default=None, help="models, datasets and the database (default: per user)"
    )
    p.add_argument("--database-url", default=None, help="SQLAlchemy URL (default: SQLite)")
    p.add_argument(
        "--no-demo", action="store_true", help="do not build the demo model at first start"
    )
    p.add_argument("--log-level", default=None, help="debug, info (default), warning, error")
    p.add_argument(
        "--grpc-port",
        type=int,
        default=None,
        help="gRPC port, on the same host (default 50051; 0 picks a free port and logs it)",
    )
    p.add_argument("--no-grpc", action="store_true", help="serve HTTP only, no gRPC")


def settings_from_args(args):
    """`Settings` from the environment, with the given flags on top."""
    from shellpga.service.settings import Settings

    overrides = {
        "host": args.host,
        "port": args.port,
        "data_dir": args.data_dir,
        "database_url": args.database_url,
        "log_level": args.log_level,
        "grpc_port": getattr(args, "grpc_port", None),
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if getattr(args, "no_demo", False):
        overrides["demo"] = False
    if getattr(args, "no_grpc", False):
        overrides["grpc_enabled"] = False
    return Settings(**overrides)


def cmd_serve(args) -> dict:
    """Run the server until interrupted; exits with status 2 for a refused configuration."""
    import uvicorn
    from pydantic import ValidationError
    from shellpga.service.app import create_app
    from shellpga.service.errors import InsecureConfiguration

    try:
        settings = settings_from_args(args)
        app = create_app(settings)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors()
        )
        print(f"shellpga serve: bad configuration: {problems}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from None
    except InsecureConfiguration as exc:
        print(f"shellpga serve: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from None
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        ws_max_size=settings.max_frame_bytes,
        timeout_graceful_shutdown=max(1, int(settings.shutdown_grace_seconds)),
    )
    draining_server(uvicorn, config, app.state.services).run()
    return {}


def draining_server(uvicorn, config, services):
    """A `uvicorn.Server` whose shutdown first stops listening and drains the fit streams
    (`OpenStreams.drain`: every frame received is answered, then each stream closes with 1012),
    and only then lets uvicorn close the connections and run the app's shutdown."""

    class DrainingServer(uvicorn.Server):
        async def shutdown(self, sockets=None):
            for server in self.servers:
                server.close()  # no new connections while the streams drain
            for sock in sockets or []:
                sock.close()
            await services.streams.drain(services.settings.shutdown_grace_seconds)
            await super().shutdown(sockets)

    return DrainingServer(config)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="shellpga serve",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(parser)
    cmd_serve(parser.parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
