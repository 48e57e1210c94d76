"""The service's configuration: one pydantic-settings object, environment variables `SHELLPGA_*`.

Every field can be set by the environment (`SHELLPGA_DATA_DIR=/srv/shellpga`, `SHELLPGA_PORT=9000`,
...) or passed to `Settings(...)` (what `shellpga serve` does with its flags: they win over the
environment). gRPC (`service/grpc_api/`) listens beside HTTP on the same host, port
SHELLPGA_GRPC_PORT (default 50051; 0 = a free port, logged), unless SHELLPGA_GRPC_ENABLED=false.
With nothing set the server runs embedded: a per-user data directory holding the
model store, the datasets and an SQLite database, bound to loopback only, with a demo model.

API keys (`SHELLPGA_API_KEYS`): a JSON object `{"<key>": ["read", "fit"], ...}`, or the short form
`<key>:read+fit,<key2>:admin`. A key may be given as `sha256:<64 hex>` (the SHA-256 of the key) so
the configuration does not hold the secret itself. Scopes: read, fit, admin (admin includes fit,
fit includes read). Without keys the server serves loopback clients only and refuses to bind any
other address.
"""

from __future__ import annotations

import ipaddress
import json
import os
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from shellpga.api.schemas import Scope
from shellpga.core import default_compilation_cache_dir, parse_cluster_spec

MiB = 1 << 20


def default_data_dir() -> Path:
    """The per-user data directory (platformdirs: ~/.local/share/shellpga on Linux)."""
    from platformdirs import user_data_path

    return user_data_path("shellpga", appauthor=False)


def is_loopback(host: str) -> bool:
    """Whether binding `host` exposes the server to this machine only."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost: may resolve to anything


def _parse_keys(value) -> dict[str, list[str]]:
    if value is None or value == "":
        return {}
    if isinstance(value, dict):
        return value
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("{"):
            try:
                return json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"api_keys is not valid JSON ({exc.msg})") from None
        keys: dict[str, list[str]] = {}
        for item in filter(None, (s.strip() for s in text.split(","))):
            key, sep, scopes = item.rpartition(":")
            if not sep or not key:
                raise ValueError(
                    "api_keys entries are '<key>:<scope>[+<scope>...]' separated by commas"
                )
            keys[key] = [s for s in scopes.split("+") if s]
        return keys
    raise ValueError("api_keys must be a JSON object or '<key>:<scopes>,...'")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SHELLPGA_", extra="ignore")

    data_dir: Path = Field(
        default_factory=default_data_dir,
        description="models/, datasets/ and the SQLite database live here",
    )
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL (e.g. postgresql+psycopg://...); default SQLite in data_dir",
    )
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    grpc_enabled: bool = Field(default=True, description="serve gRPC beside HTTP (same host)")
    grpc_port: int = Field(
        default=50051, ge=0, le=65535, description="the gRPC port; 0 picks a free one (logged)"
    )
    grpc_workers: int = Field(
        default=16, ge=1, description="gRPC calls at once (streams included); more are refused"
    )
    log_level: str = "info"

    max_upload_bytes: int = Field(
        default=256 * MiB, ge=1024, description="any request body (uploads, JSON, batches)"
    )
    max_decompressed_bytes: int | None = Field(
        default=None,
        ge=1024,
        description="what the compressed files of one request (.gz meshes, .npz entries) may "
        "expand to, together; past it: 413. Default: max_upload_bytes, so compression never lets "
        "a request cost more than an uncompressed upload could",
    )
    max_dataset_meshes: int = Field(default=1000, ge=1)
    max_markers: int = Field(default=10_000, ge=1, description="markers per frame")
    max_frame_bytes: int = Field(default=4 * MiB, ge=64, description="one WebSocket message")
    max_batch_frames: int = Field(default=100_000, ge=1, description="frames in one batch request")
    max_playback_frames: int = Field(
        default=10_000, ge=1, description="frames of one playback request (GET .../frames)"
    )
    max_stream_backlog: int = Field(
        default=256,
        ge=1,
        description="frames of one WebSocket stream received and not yet fitted; a frame past "
        "it is answered with the error too_many_frames",
    )

    max_running_solves: int = Field(
        default_factory=lambda: os.cpu_count() or 1,
        ge=1,
        description="projections, edits and reconstructions solved at once (default: the cores)",
    )
    max_waiting_solves: int | None = Field(
        default=None,
        ge=0,
        description="solves queued for a slot; past it a request gets 503 overloaded with "
        "Retry-After. Default: twice max_running_solves",
    )

    max_build_jobs: int = Field(default=1, ge=1, description="builds running at once")
    resume_jobs: bool = Field(
        default=True, description="re-queue jobs a restart interrupted (else mark them failed)"
    )
    max_job_attempts: int = Field(
        default=2, ge=1, description="starts of a job before an interrupted one is marked failed"
    )
    db_busy_seconds: float = Field(
        default=10.0,
        gt=0,
        description="how long a write waits while another writer holds the SQLite database's "
        "lock; past it the request is answered 503 database_busy with Retry-After",
    )
    shutdown_grace_seconds: float = Field(
        default=10.0, ge=0, description="how long shutdown waits for running jobs to stop"
    )

    api_keys: Annotated[dict[str, list[Scope]], NoDecode] = Field(default_factory=dict, repr=False)
    dask_address: str | None = Field(
        default=None,
        description="build jobs run their tasks on this Dask cluster: a scheduler address "
        "(tcp://host:8786), or local:N for a LocalCluster of N worker processes; unset: in-process",
    )
    demo: bool = Field(default=True, description="build a small demo model on first start")
    jax_cache: str = Field(
        default_factory=lambda: str(default_compilation_cache_dir()),
        description="The folder of compiled kernel executables, shared by every shellpga process "
        "that names it; 'off' for none",
    )

    # Test only (tests/service_tests/test_service_streams.py): leave at their defaults.
    test_fit_delay_seconds: float = Field(
        default=0.0,
        ge=0,
        description="TEST ONLY: every frame's fit first sleeps this long (a slow solve, for the "
        "stream tests); 0 in any real deployment",
    )
    test_solve_delay_seconds: float = Field(
        default=0.0,
        ge=0,
        description="TEST ONLY: every admitted projection, edit or reconstruction first holds its "
        "solve slot this long (a slow solve, for the admission tests); 0 in any real deployment",
    )
    test_fallback_frames: str = Field(
        default="",
        description="TEST ONLY: comma-separated frame indices (of every session) whose fit is "
        "replaced by the mean and flagged as a projection that fell back to it; empty in any "
        "real deployment",
    )

    @field_validator("api_keys", mode="before")
    @classmethod
    def _keys(cls, value):
        keys = _parse_keys(value)
        if not isinstance(keys, dict):
            raise ValueError("api_keys must map keys to lists of scopes")
        for key, scopes in keys.items():
            if not isinstance(key, str) or len(key) < 8:
                raise ValueError("API keys must be strings of at least 8 characters")
            if not scopes:
                raise ValueError("every API key needs at least one scope (read, fit, admin)")
        return keys

    @field_validator("dask_address", mode="before")
    @classmethod
    def _dask(cls, value):
        if value is None or not str(value).strip():
            return None
        parse_cluster_spec(str(value))  # ParameterError (a ValueError) names what is wrong
        return str(value).strip()

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{Path(self.data_dir) / 'shellpga.db'}"

    @property
    def decompressed_limit(self) -> int:
        """`max_decompressed_bytes`, or `max_upload_bytes` when unset."""
        return self.max_decompressed_bytes or self.max_upload_bytes

    @property
    def waiting_solves(self) -> int:
        """`max_waiting_solves`, or twice `max_running_solves` when unset."""
        return (
            2 * self.max_running_solves
            if self.max_waiting_solves is None
            else self.max_waiting_solves
        )

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)

    @property
    def loopback_only(self) -> bool:
        return is_loopback(self.host)
