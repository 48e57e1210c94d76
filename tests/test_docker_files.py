"""docker/Dockerfile and docker/compose.yaml, checked against the project (no Docker engine runs
here): every file COPY'd exists, every SHELLPGA_* variable is a setting the service reads, every
command and flag is one the `shellpga` CLI (or Dask's) accepts, the ports are the settings'
defaults, the volumes hold what the settings point at, and the addresses of the profiles name
the services that serve them."""

from __future__ import annotations

import importlib.metadata
import re
import shlex
import tomllib
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML (dev dependency) parses compose.yaml")

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE = DOCKER / "compose.yaml"

#: SHELLPGA_* variables read outside `Settings`, and the file that reads each: none today.
NON_SETTINGS_VARS: dict[str, Path] = {}
#: Variables of the compose file that are Compose's own (publish ports, image, replicas).
COMPOSE_ONLY_VARS = {
    "IMAGE",
    "HTTP_PUBLISH",
    "GRPC_PUBLISH",
    "DASK_DASHBOARD_PUBLISH",
    "DASK_WORKERS",
    "POSTGRES_PASSWORD",
}
_INTERPOLATION = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}")


# --- parsing ---------------------------------------------------------------------------------


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) per instruction, continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in DOCKERFILE.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue
        pending += (" " if pending else "") + line.rstrip("\\").strip()
        if line.endswith("\\"):
            continue
        word, _, rest = pending.partition(" ")
        out.append((word.upper(), rest.strip()))
        pending = ""
    assert not pending, "a continuation line ends the Dockerfile"
    return out


def instructions(name: str) -> list[str]:
    return [args for word, args in dockerfile_instructions() if word == name]


def exec_form(args: str) -> list[str]:
    """A JSON-array (exec form) instruction's words."""
    import json

    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(w, str) for w in value), args
    return value


def dockerfile_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for args in instructions("ENV"):
        for item in shlex.split(args):
            key, sep, value = item.partition("=")
            assert sep, f"ENV {args!r}: use the KEY=value form"
            env[key] = value
    return env


def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def resolve(value: str, required: str = "docker-test-key:admin") -> str:
    """Compose interpolation with the defaults (`${X:-d}` -> d, `${X:?msg}` -> `required`)."""

    def sub(m: re.Match) -> str:
        op, word = m.group(2), m.group(3) or ""
        if op in (":-", "-"):
            return word
        if op in (":?", "?"):
            return required
        return ""

    return _INTERPOLATION.sub(sub, str(value))


def settings_fields() -> set[str]:
    from shellpga.service.settings import Settings

    return set(Settings.model_fields)


def setting_name(var: str) -> str:
    assert var.startswith("SHELLPGA_"), var
    return var.removeprefix("SHELLPGA_").lower()


def check_shellpga_var(var: str) -> None:
    if var in NON_SETTINGS_VARS:
        assert var in NON_SETTINGS_VARS[var].read_text(), f"{var} is not read where listed"
        return
    assert setting_name(var) in settings_fields(), f"{var}: no such setting in service/settings.py"


def service_env(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def console_scripts() -> set[str]:
    return {ep.name for ep in importlib.metadata.entry_points(group="console_scripts")}


def check_shellpga_command(words: list[str]) -> None:
    """`shellpga ...` parses with the real CLI parser (subcommand and flags)."""
    from shellpga.cli.main import build_parser

    assert words[0] == "shellpga", words
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "shellpga" in project["scripts"]
    try:
        build_parser().parse_args(words[1:])
    except SystemExit as exc:  # argparse's refusal
        raise AssertionError(f"`{' '.join(words)}` is refused by the shellpga CLI") from exc


def check_dask_command(words: list[str]) -> dict[str, str]:
    """`dask scheduler|worker ...`: the console script exists and every flag is the command's;
    returns {flag: value}."""
    assert words[0] == "dask" and "dask" in console_scripts(), words
    if words[1] == "scheduler":
        from distributed.cli.dask_scheduler import main as command
    elif words[1] == "worker":
        from distributed.cli.dask_worker import main as command
    else:
        raise AssertionError(f"unknown dask subcommand {words[1]!r}")
    known = {opt for p in command.params for opt in p.opts}
    flags, i = {}, 2
    while i < len(words):
        w = words[i]
        if w.startswith("--"):
            assert w in known, f"`dask {words[1]}` has no option {w}"
            flags[w] = words[i + 1] if i + 1 < len(words) else ""
            i += 2
        else:
            flags.setdefault("args", w)
            i += 1
    return flags


# --- the Dockerfile --------------------------------------------------------------------------


def test_dockerfile_is_multistage_and_non_root():
    stages = instructions("FROM")
    assert len(stages) >= 2, "a build stage and a runtime stage"
    names = [re.search(r"\bAS\s+(\S+)", s, re.IGNORECASE) for s in stages]
    built = {m.group(1) for m in names if m}
    copies_from = [re.search(r"--from=(\S+)", c) for c in instructions("COPY")]
    assert any(m and m.group(1) in built for m in copies_from), "the runtime copies from a stage"
    users = instructions("USER")
    assert users and users[-1] not in ("root", "0"), "the image runs as an unprivileged user"
    runs = " ".join(instructions("RUN"))
    assert re.search(rf"useradd\b[^&]*\b{re.escape(users[-1])}\b", runs), "the user is created"


def test_dockerfile_copies_existing_files_and_installs_extras():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    for args in instructions("COPY"):
        words = shlex.split(args)
        if any(w.startswith("--from=") for w in words):
            continue
        sources = [w for w in words if not w.startswith("--")][:-1]
        for src in sources:
            assert (ROOT / src).exists(), f"COPY {src}: not in the build context (the repo root)"
    installs = re.findall(r'pip install "\.\[([^\]]+)\]"', " ".join(instructions("RUN")))
    assert installs, "the build stage installs the project with its extras"
    for selected in installs:
        for extra in selected.split(","):
            assert extra.strip() in extras, f"pip install .[{extra}]: no such extra"
    assert "psycopg" in " ".join(extras["postgres"])
    # the readme setuptools needs is COPY'd with pyproject.toml
    readme = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["readme"]
    assert any(readme in shlex.split(a) for a in instructions("COPY"))


def test_dockerfile_environment_ports_volumes_and_command():
    env = dockerfile_env()
    for var in env:
        if var.startswith("SHELLPGA_"):
            check_shellpga_var(var)
    from shellpga.service.settings import Settings

    defaults = Settings.model_fields
    exposed = {int(p.split("/")[0]) for a in instructions("EXPOSE") for p in a.split()}
    assert exposed == {defaults["port"].default, defaults["grpc_port"].default}
    assert int(env["SHELLPGA_PORT"]) == defaults["port"].default
    assert int(env["SHELLPGA_GRPC_PORT"]) == defaults["grpc_port"].default
    volumes = {v for a in instructions("VOLUME") for v in exec_form(a)}
    assert {env["SHELLPGA_DATA_DIR"], env["SHELLPGA_JAX_CACHE"]} <= volumes
    # the settings accept the image's environment (0.0.0.0 needs keys: given at run time)
    fields = {
        setting_name(k): v
        for k, v in env.items()
        if k.startswith("SHELLPGA_") and setting_name(k) in settings_fields()
    }
    Settings(**fields, api_keys="docker-test-key:admin")
    (cmd,) = instructions("CMD")
    check_shellpga_command(exec_form(cmd))


def test_dockerfile_healthcheck_probes_healthz():
    (check,) = instructions("HEALTHCHECK")
    words = exec_form(check[check.index("CMD") + 3 :].strip())
    assert words[:2] == ["python", "-c"], words
    compile(words[2], "HEALTHCHECK", "exec")  # valid Python
    assert "/healthz" in words[2] and "SHELLPGA_PORT" in words[2]
    from shellpga.service.routers.health import router

    assert "/healthz" in {r.path for r in router.routes}


# --- the compose file ------------------------------------------------------------------------


def test_compose_services_and_profiles():
    c = compose()
    services = c["services"]
    assert "profiles" not in services["shellpga"], "the service runs without a profile"
    assert services["postgres"]["profiles"] == ["postgres"]
    assert services["dask-scheduler"]["profiles"] == ["dask"]
    assert services["dask-worker"]["profiles"] == ["dask"]
    for name in ("shellpga", "dask-scheduler", "dask-worker"):
        build = services[name]["build"]
        context = (DOCKER / build["context"]).resolve()
        assert context == ROOT and (context / build["dockerfile"]) == DOCKERFILE, name
    for dep, spec in services["shellpga"]["depends_on"].items():
        assert dep in services and spec["required"] is False, dep  # only with its profile
    named = set(c.get("volumes") or {})
    for name, s in services.items():
        for v in s.get("volumes", []):
            source = v.split(":")[0]
            assert source in named, f"{name}: volume {source} is not declared"


def test_compose_variables_exist():
    text = COMPOSE.read_text()
    for var, _, _ in _INTERPOLATION.findall(text):
        if var.startswith("SHELLPGA_"):
            check_shellpga_var(var)
        else:
            assert var in COMPOSE_ONLY_VARS, f"${{{var}}}: unknown variable"
    readme = (DOCKER / "README.md").read_text()
    for var in COMPOSE_ONLY_VARS:
        assert var in readme, f"docker/README.md does not document {var}"
    for s in compose()["services"].values():
        for var in service_env(s):
            if var.startswith("SHELLPGA_"):
                check_shellpga_var(var)


def test_compose_service_settings_ports_and_volumes():
    from shellpga.service.settings import Settings

    s = compose()["services"]["shellpga"]
    env = {k: resolve(v) for k, v in service_env(s).items()}
    assert "${SHELLPGA_API_KEYS:?" in COMPOSE.read_text(), "keys are required (0.0.0.0)"
    fields = {setting_name(k): v for k, v in env.items() if setting_name(k) in settings_fields()}
    settings = Settings(**fields)  # every value valid; empty addresses: SQLite, in-process
    assert settings.auth_enabled and not settings.loopback_only
    assert settings.database_url in (None, "") and settings.dask_address is None
    published = {int(resolve(p).split(":")[-1]) for p in s["ports"]}
    assert published == {settings.port, settings.grpc_port}
    exposed = {int(p) for a in instructions("EXPOSE") for p in a.split()}
    assert published == exposed
    mounts = {v.split(":")[1] for v in s["volumes"]}
    assert {str(settings.data_dir), env["SHELLPGA_JAX_CACHE"]} <= mounts
    assert env["SHELLPGA_JAX_CACHE"] == dockerfile_env()["SHELLPGA_JAX_CACHE"]


def test_compose_postgres_profile_url():
    """The URL documented for the profile names the postgres service, its user and database,
    and a dialect whose driver is the postgres extra."""
    from sqlalchemy.engine import make_url

    text = COMPOSE.read_text()
    urls = set(re.findall(r"postgresql\+psycopg://\S+", text))
    assert urls, "the postgres profile's SHELLPGA_DATABASE_URL is documented in compose.yaml"
    pg = compose()["services"]["postgres"]
    pg_env = {k: resolve(v) for k, v in service_env(pg).items()}
    for raw in urls:
        url = make_url(resolve(raw))
        assert url.drivername == "postgresql+psycopg"
        assert url.host == "postgres" and url.port == 5432
        assert url.username == pg_env["POSTGRES_USER"] and url.database == pg_env["POSTGRES_DB"]
        assert url.password == pg_env["POSTGRES_PASSWORD"]
    from shellpga.service.settings import Settings

    Settings(database_url=resolve(next(iter(urls))))


def test_compose_dask_profile_commands_and_address():
    services = compose()["services"]
    sched = check_dask_command(services["dask-scheduler"]["command"])
    worker = check_dask_command(services["dask-worker"]["command"])
    address = f"tcp://dask-scheduler:{sched['--port']}"
    assert worker["args"] == address, "the workers connect to the scheduler service"
    documented = [line for line in COMPOSE.read_text().splitlines() if "profile dask" in line]
    assert documented and all(address in line for line in documented), (
        "the service's SHELLPGA_DASK_ADDRESS for the profile is the scheduler's"
    )
    from shellpga.service.settings import Settings

    assert Settings(dask_address=address).dask_address == address  # a valid address
    for name in ("dask-scheduler", "dask-worker"):
        assert services[name]["healthcheck"]["disable"] is True  # the image's probes REST


# --- the build context ---------------------------------------------------------------------


def dockerignore_patterns() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    patterns = [line.strip() for line in lines if line.strip() and not line.startswith("#")]
    assert not any(p.startswith("!") for p in patterns), "exceptions (!) are not checked here"
    return patterns


def dockerignored(path: str, patterns: list[str]) -> bool:
    """Whether Docker leaves `path` (relative to the context) out: a pattern matches the path or
    one of its parent folders; `**/` matches any number of folders (filepath.Match otherwise)."""
    from fnmatch import fnmatchcase

    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    for pattern in patterns:
        pattern = pattern.strip("/")
        for prefix in prefixes:
            if pattern.startswith("**/"):
                tail = pattern[3:]
                if fnmatchcase(prefix.split("/")[-1], tail) or fnmatchcase(prefix, tail):
                    return True
            elif "/" not in pattern and fnmatchcase(prefix, pattern):
                return True
            elif fnmatchcase(prefix, pattern):
                return True
    return False


def test_dockerignore_keeps_the_environment_and_data_out_and_the_sources_in():
    patterns = dockerignore_patterns()
    for path in (
        ".venv/lib/python3.11/site-packages/jax/__init__.py",
        ".git/HEAD",
        "core/__pycache__/newton.cpython-311.pyc",
        ".pytest_cache/v/cache/lastfailed",
        ".ruff_cache/CACHEDIR.TAG",
        ".jax_cache/jit_x",
        "build/lib/x.py",
        "dist/shellpga-0.1.0.whl",
        "src/shellpga.egg-info/PKG-INFO",
        "demo-out/tube_0.ply",
        "data/cactus0.ply",
        "mean.ply",
        "cactus.spga",
        "seq.npz",
        "viewer/node_modules/three/package.json",  # the viewer stage runs npm ci itself
        "service/viewer_static/viewer.js",  # and builds the page anew
        "service/viewer_static/index.html",
    ):
        assert dockerignored(path, patterns), f"{path} would be sent as build context"
    for args in instructions("COPY"):
        words = shlex.split(args)
        if any(w.startswith("--from=") for w in words):
            continue
        for src in [w for w in words if not w.startswith("--")][:-1]:
            files = [ROOT / src] if (ROOT / src).is_file() else (ROOT / src).rglob("*.py")
            for f in files:
                rel = f.relative_to(ROOT).as_posix() if f.is_absolute() else str(f)
                if "__pycache__" not in rel:
                    assert not dockerignored(rel, patterns), f"COPY {src}: {rel} is ignored"
    # the package links themselves (rglob does not enter linked folders)
    for name in ("core", "api", "service", "cli"):
        assert not dockerignored(f"src/shellpga/{name}", patterns)


def test_compose_version_requirement_is_stated():
    """`depends_on: {required: false}` needs Compose 2.20 or later: docker/README.md says so."""
    text = COMPOSE.read_text()
    if "required: false" in text:
        readme = (DOCKER / "README.md").read_text()
        assert re.search(r"Compose v?2\.20", readme), "docker/README.md states Compose 2.20+"
