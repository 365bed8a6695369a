"""The container of the service (docker/Dockerfile, docker/compose.yaml), checked without a
Docker engine (none runs on these machines).

- The compose file parses and is coherent: the service builds docker/Dockerfile, its
  DATABASE_URL names the postgres service, every variable it sets is a real setting of
  ``app.settings.Settings``, the secrets come from the environment (``${VAR:?...}``).
- The Dockerfile's final stage runs as a non-root user, exposes 8000, has a HEALTHCHECK on
  /healthz, and its ENTRYPOINT + CMD (JSON exec form) start ``dempc serve`` on 0.0.0.0:8000.
- What the image would do, done here: the wheel is built from exactly the files the build
  stage COPYs, installed with its dependencies into a fresh virtualenv (as the runtime stage
  does), and the Dockerfile's command is run from that virtualenv in a folder outside the
  checkout (port swapped for a free one), on SQLite and on PostgreSQL (a fresh schema, when
  DEMPC_TEST_POSTGRES_URL is set): /healthz answers, the HEALTHCHECK command passes, the
  database is migrated to the head revision, the operator signs in and reads the market,
  SIGTERM stops it in seconds. It runs with an empty time-zone path (PYTHONTZPATH=""), as on
  a slim base without the system's tz database, so the feeder's time zone must come from the
  wheel's dependencies.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import tomllib
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from sqlalchemy import create_engine, text
from sqlalchemy.pool import NullPool

from app.settings import Settings

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "docker" / "Dockerfile"
COMPOSE = REPO / "docker" / "compose.yaml"
OPERATOR_ID, OPERATOR_SECRET = "operator", "container-test-secret-0123456789"
START_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 10.0


# ----------------------------------------------------------------------------- Dockerfile


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[tuple[str, str]] = field(default_factory=list)  # (KEYWORD, arguments)

    def all(self, keyword: str) -> list[str]:
        return [args for kw, args in self.instructions if kw == keyword]

    def last(self, keyword: str) -> str | None:
        found = self.all(keyword)
        return found[-1] if found else None


def parse_dockerfile(path: Path) -> list[Stage]:
    """The stages of a Dockerfile: comments dropped, backslash continuations joined, each
    instruction as (KEYWORD, arguments); enough for the instructions this project uses."""
    logical: list[str] = []
    pending = ""
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):  # a comment inside a continued instruction
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        logical.append(pending + line)
        pending = ""
    assert not pending, f"{path}: the last instruction ends with a backslash"
    stages: list[Stage] = []
    for line in logical:
        keyword, _, args = line.partition(" ")
        keyword, args = keyword.upper(), args.strip()
        if keyword == "FROM":
            parts = args.split()
            parts = [p for p in parts if not p.startswith("--platform")]
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else None
            stages.append(Stage(parts[0], name))
            continue
        assert stages, f"{path}: {keyword} before the first FROM"
        stages[-1].instructions.append((keyword, args))
    assert stages, f"{path}: no FROM"
    return stages


def exec_form(args: str, what: str) -> list[str]:
    """A JSON-array (exec form) argument list; a shell-form string fails the check."""
    try:
        value = json.loads(args)
    except json.JSONDecodeError:
        value = None
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), (
        f"{what} is not in JSON exec form: {args}")
    return value


def dockerfile_env(stage: Stage) -> dict[str, str]:
    """The stage's ENV as a dict (``ENV K=V K2=V2`` and ``ENV K V``), values unexpanded."""
    env: dict[str, str] = {}
    for args in stage.all("ENV"):
        words = shlex.split(args)
        if words and "=" not in words[0]:
            env[words[0]] = " ".join(words[1:])
            continue
        for word in words:
            key, _, value = word.partition("=")
            env[key] = value
    return env


def entry_command(stage: Stage) -> list[str]:
    entrypoint = stage.last("ENTRYPOINT")
    cmd = stage.last("CMD")
    argv = exec_form(entrypoint, "ENTRYPOINT") if entrypoint else []
    argv += exec_form(cmd, "CMD") if cmd else []
    assert argv, "the final stage has neither ENTRYPOINT nor CMD"
    return argv


def option(argv: list[str], name: str) -> str | None:
    for k, word in enumerate(argv):
        if word == name and k + 1 < len(argv):
            return argv[k + 1]
        if word.startswith(name + "="):
            return word.split("=", 1)[1]
    return None


def replace_option(argv: list[str], name: str, value: str) -> list[str]:
    out = list(argv)
    for k, word in enumerate(out):
        if word == name:
            out[k + 1] = value
            return out
        if word.startswith(name + "="):
            out[k] = f"{name}={value}"
            return out
    raise AssertionError(f"{name} not in {argv}")


@pytest.fixture(scope="module")
def stages() -> list[Stage]:
    return parse_dockerfile(DOCKERFILE)


@pytest.fixture(scope="module")
def final(stages: list[Stage]) -> Stage:
    return stages[-1]


def test_dockerfile_is_multi_stage_and_builds_the_wheel(stages: list[Stage]) -> None:
    assert len(stages) >= 2, "a build stage and a runtime stage"
    build, final = stages[0], stages[-1]
    assert any("pip wheel" in r and "--no-deps" in r for r in build.all("RUN")), build
    assert final.base.startswith("python:3.11") and "slim" in final.base, final.base
    froms = [a for a in final.all("COPY") if a.startswith("--from=")]
    assert any(a.split()[0] == f"--from={build.name}" for a in froms), (
        "the runtime stage copies the build stage's wheel")
    assert any("pip install" in r and ".whl" in r for r in final.all("RUN"))


def test_dockerfile_final_stage_runs_as_non_root(final: Stage) -> None:
    user = final.last("USER")
    assert user, "no USER in the final stage: it would run as root"
    name, _, group = user.partition(":")
    assert name not in ("root", "0") and group not in ("root", "0"), user
    assert name.isdigit() and int(name) >= 1000, f"a fixed numeric uid, not {user}"


def test_dockerfile_data_dir_is_the_users(final: Stage) -> None:
    env = dockerfile_env(final)
    url = env.get("DATABASE_URL", "")
    assert url.startswith("sqlite:////"), f"DATABASE_URL defaults to an absolute SQLite path: {url}"
    data_dir = str(Path(url.removeprefix("sqlite:///")).parent)
    uid = final.last("USER").partition(":")[0]
    runs = " ".join(final.all("RUN"))
    assert re.search(rf"mkdir -p [^&]*{re.escape(data_dir)}", runs), runs
    assert re.search(rf"chown [^&]*{uid}[^&]* {re.escape(data_dir)}", runs), (
        f"{data_dir} is not given to uid {uid}")
    # Every setting the image sets is one that the service reads.
    names = setting_env_names()
    for key in env:
        if key.startswith("DEMPC_") or key == "DATABASE_URL":
            assert key in names, f"ENV {key} is no setting of app.settings.Settings"


def test_dockerfile_exposes_8000_with_a_healthcheck(final: Stage) -> None:
    exposed = " ".join(final.all("EXPOSE")).split()
    assert "8000" in exposed or "8000/tcp" in exposed, exposed
    check = final.last("HEALTHCHECK")
    assert check, "no HEALTHCHECK"
    argv = healthcheck_argv(final)
    assert argv[0] in ("python", "python3", "/opt/dempc/bin/python"), (
        f"slim images have no curl: {argv}")
    assert "http://127.0.0.1:8000/healthz" in " ".join(argv), argv


def healthcheck_argv(stage: Stage) -> list[str]:
    check = stage.last("HEALTHCHECK") or ""
    _, sep, cmd = check.partition("CMD ")
    assert sep, f"HEALTHCHECK without CMD: {check}"
    return exec_form(cmd.strip(), "HEALTHCHECK CMD")


def test_dockerfile_command_serves_on_all_interfaces(final: Stage) -> None:
    argv = entry_command(final)
    assert argv[:2] == ["dempc", "serve"], argv
    assert option(argv, "--host") == "0.0.0.0", argv
    assert option(argv, "--port") == "8000", argv
    # The venv's bin comes first on PATH, so "dempc" is the installed entry point.
    path = dockerfile_env(final).get("PATH", "")
    venv_bin = path.split(":")[0]
    assert venv_bin.endswith("/bin") and any(
        venv_bin.removesuffix("/bin") in r and "venv" in r for r in final.all("RUN")), path


def test_dockerignore_keeps_the_venv_and_git_out() -> None:
    ignored = {line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")}
    for entry in (".venv", ".git", "**/__pycache__"):
        assert entry in ignored, f".dockerignore lacks {entry}"
    # Nothing the build stage copies is ignored.
    for src in copied_sources(parse_dockerfile(DOCKERFILE)[0]):
        assert src not in ignored, f"the build stage copies {src}, which .dockerignore drops"


# ----------------------------------------------------------------------------- compose


def setting_env_names() -> set[str]:
    """The environment variables ``Settings`` reads: each field's aliases, or its name with
    the prefix (pydantic-settings matches them case-insensitively; these are the spellings
    the README gives)."""
    prefix = Settings.model_config.get("env_prefix", "")
    names: set[str] = set()
    for name, info in Settings.model_fields.items():
        alias = info.validation_alias
        if alias is None:
            names.add((prefix + name).upper())
        elif isinstance(alias, str):
            names.add(alias.upper())
        else:  # AliasChoices
            names.update(str(c).upper() for c in alias.choices if isinstance(c, str))
    return names


@pytest.fixture(scope="module")
def compose() -> dict:
    doc = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), doc
    return doc


def service_env(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):  # ["K=V", ...]
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


REQUIRED_VAR = re.compile(r"^\$\{([A-Z_][A-Z0-9_]*):\?[^}]+\}$")


def test_compose_builds_the_dockerfile(compose: dict) -> None:
    dempc = compose["services"]["dempc"]
    build = dempc["build"]
    context = (COMPOSE.parent / build["context"]).resolve()
    assert context == REPO, context
    assert (context / build["dockerfile"]).resolve() == DOCKERFILE
    ports = [str(p) for p in dempc.get("ports", [])]
    assert any(p.split(":")[-1].split("/")[0] == "8000" for p in ports), ports


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's interpolation of ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``,
    ``${VAR:?message}`` and ``${VAR?message}`` (a required variable that is unset, or empty
    with ``:?``, is an error: compose refuses to start)."""

    def one(m: re.Match) -> str:
        name, op, arg = m.group(1), m.group(2) or "", m.group(3) or ""
        have = env.get(name)
        if op in (":?", "?"):
            if have is None or (op == ":?" and have == ""):
                raise KeyError(f"{name}: {arg}")
            return have
        if op in (":-", "-"):
            return have if have not in (None, "") or (op == "-" and have is not None) else arg
        return have or ""

    return re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}", one, value)


COMPOSE_ENV = {"DEMPC_OPERATOR_CLIENT_ID": "op-id", "DEMPC_OPERATOR_CLIENT_SECRET": "op-secret",
               "POSTGRES_PASSWORD": "pg-password"}


def test_compose_database_is_the_postgres_service(compose: dict) -> None:
    services = compose["services"]
    pg, dempc = services["postgres"], services["dempc"]
    assert str(pg["image"]).startswith("postgres:16"), pg["image"]
    test = pg["healthcheck"]["test"]
    assert "pg_isready" in (" ".join(test) if isinstance(test, list) else test), test
    volume = pg["volumes"][0].split(":")[0]
    assert volume in (compose.get("volumes") or {}), f"{volume} is not a named volume"
    assert dempc["depends_on"]["postgres"]["condition"] == "service_healthy"
    url = urllib.parse.urlsplit(interpolate(service_env(dempc)["DATABASE_URL"], COMPOSE_ENV))
    assert url.scheme == "postgresql+psycopg", url
    assert url.hostname == "postgres", f"DATABASE_URL names {url.hostname}, not the service"
    penv = {k: interpolate(v, COMPOSE_ENV) for k, v in service_env(pg).items()}
    assert url.path.lstrip("/") == penv["POSTGRES_DB"], (url, penv)
    assert url.username == penv["POSTGRES_USER"], (url, penv)
    assert url.password == penv["POSTGRES_PASSWORD"], (url, penv)
    # The URL SQLAlchemy gets is one it can read, for the psycopg driver.
    from sqlalchemy.engine import make_url

    assert make_url(url.geturl()).get_driver_name() == "psycopg"


def test_compose_sets_only_real_settings(compose: dict, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    names = setting_env_names()
    env = service_env(compose["services"]["dempc"])
    unknown = sorted(set(env) - names)
    assert not unknown, f"not settings of app.settings.Settings: {unknown} (known: {names})"
    assert {"DATABASE_URL", "DEMPC_OPERATOR_CLIENT_ID", "DEMPC_OPERATOR_CLIENT_SECRET"} <= set(
        env)
    # What the service gets is valid: Settings read from exactly that environment.
    for key in list(os.environ):
        if key.startswith("DEMPC_") or key == "DATABASE_URL":
            monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, interpolate(value, COMPOSE_ENV))
    got = Settings()
    assert got.database_url == interpolate(env["DATABASE_URL"], COMPOSE_ENV)
    assert got.operator_client_id == "op-id" and got.operator_client_secret == "op-secret"


def test_compose_secrets_come_from_the_environment(compose: dict) -> None:
    for sname, service in compose["services"].items():
        for key, value in service_env(service).items():
            if any(word in key for word in ("SECRET", "PASSWORD", "CLIENT_ID")):
                m = REQUIRED_VAR.match(value)
                assert m and m.group(1) == key, (
                    f"{sname}.{key} must be ${{{key}:?message}}, not {value!r}")
    # Without them compose refuses to start (no fallback value in the file).
    env = service_env(compose["services"]["dempc"])
    for missing in COMPOSE_ENV:
        partial = {k: v for k, v in COMPOSE_ENV.items() if k != missing}
        with pytest.raises(KeyError, match=missing):
            for value in [*env.values(), *service_env(compose["services"]["postgres"]).values()]:
                interpolate(value, partial)
    # The password inside DATABASE_URL is a required variable too, and no other literal.
    url = env["DATABASE_URL"]
    assert "${POSTGRES_PASSWORD:?" in url, url
    assert interpolate(url, COMPOSE_ENV).count("pg-password") == 1


# ----------------------------------------------------------------------------- the wheel


def copied_sources(build: Stage) -> list[str]:
    srcs: list[str] = []
    for args in build.all("COPY"):
        words = [w for w in shlex.split(args) if not w.startswith("--")]
        assert not args.startswith("--from"), "the build stage copies from the context only"
        srcs += words[:-1]
    return srcs


def build_context(build: Stage, target: Path) -> Path:
    """The build stage's file system after its COPY lines, from the repository: what
    ``pip wheel`` sees in the image (COPY's rules: several sources, or a destination ending
    in /, go into the destination folder; a folder's contents are copied)."""
    workdir = Path("/")
    root = target / "root"
    for kw, args in build.instructions:
        if kw == "WORKDIR":
            workdir = workdir / args
            (root / workdir.relative_to("/")).mkdir(parents=True, exist_ok=True)
        if kw != "COPY":
            continue
        words = [w for w in shlex.split(args) if not w.startswith("--")]
        *srcs, dest = words
        into_dir = len(srcs) > 1 or dest.endswith("/") or dest in (".", "./")
        dest_path = root / (workdir / dest).relative_to("/")
        for src in srcs:
            source = REPO / src
            assert source.exists(), f"COPY {src}: not in the repository"
            if source.is_dir():
                shutil.copytree(source, dest_path, dirs_exist_ok=True,
                                ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
            else:
                out = dest_path / source.name if into_dir else dest_path
                out.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, out)
    return root / workdir.relative_to("/")


@dataclass
class Installed:
    context: Path  # the build stage's WORKDIR after its COPY lines
    wheel: Path
    venv: Path
    build_s: float
    install_s: float

    @property
    def bin(self) -> Path:
        return self.venv / "bin"


def report(request: pytest.FixtureRequest, line: str) -> None:
    """A line on the terminal, past pytest's output capture (shown with -q too)."""
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")
    capman = request.config.pluginmanager.get_plugin("capturemanager")
    if reporter is None or capman is None:
        print(line)
        return
    with capman.global_and_fixture_disabled():
        reporter.write("\n" + line + "\n")


def clean_env(**extra: str) -> dict[str, str]:
    """The environment of a process of the installed service: nothing of this checkout
    (no PYTHONPATH, no virtualenv, no DEMPC_* or DATABASE_URL of the caller)."""
    env = {k: v for k, v in os.environ.items()
           if not (k.startswith(("DEMPC_", "PYTHON")) or k in ("DATABASE_URL", "VIRTUAL_ENV"))}
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def installed(request: pytest.FixtureRequest, stages: list[Stage],
              tmp_path_factory: pytest.TempPathFactory) -> Installed:
    """The wheel, built from the build stage's files, installed into a fresh virtualenv with
    its dependencies (from the package registry, or pip's cache)."""
    tmp = tmp_path_factory.mktemp("container")
    src = build_context(stages[0], tmp / "context")
    wheels = tmp / "wheels"
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", str(src),
                           "-w", str(wheels)], cwd=tmp, env=clean_env(),
                          capture_output=True, text=True, timeout=600)
    build_s = time.monotonic() - t0
    assert done.returncode == 0, done.stdout + done.stderr
    (wheel,) = wheels.glob("dempc_market-*.whl")
    venv = tmp / "venv"
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    done = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q",
                           str(wheel)], cwd=tmp, env=clean_env(), capture_output=True,
                          text=True, timeout=900)
    install_s = time.monotonic() - t0
    assert done.returncode == 0, done.stdout + done.stderr
    report(request, f"test_container: wheel built in {build_s:.1f} s; virtualenv created and "
           f"the wheel installed with its dependencies in {install_s:.1f} s")
    return Installed(src, wheel, venv, build_s, install_s)


def packages() -> list[str]:
    """The top-level packages of pyproject's [tool.setuptools.packages.find] include."""
    conf = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    include = conf["tool"]["setuptools"]["packages"]["find"]["include"]
    return sorted({p.rstrip("*").rstrip(".") for p in include})


def test_build_stage_copies_what_the_wheel_needs(stages: list[Stage]) -> None:
    copied = {Path(s).as_posix().rstrip("/") for s in copied_sources(stages[0])}
    needed = {"pyproject.toml", "README.md", *packages()}  # README.md: pyproject's readme
    assert needed <= copied, f"the build stage does not COPY {sorted(needed - copied)}"


def _package_files(root: Path) -> tuple[set[str], set[str]]:
    """The files under ``root`` that the wheel must hold: every module of every package (a
    folder with __init__.py under the packages pyproject includes) and every data file
    beside them or in a data folder of theirs (json, csv, md, mako ...)."""
    modules, data = set(), set()
    for top in packages():
        for path in (root / top).rglob("*"):
            if "__pycache__" in path.parts or not path.is_file():
                continue
            rel = path.relative_to(root).as_posix()
            if path.suffix == ".py":
                if (path.parent / "__init__.py").is_file():
                    modules.add(rel)
            elif path.suffix in (".json", ".csv", ".md", ".mako", ".ini", ".toml", ".sql"):
                data.add(rel)
    return modules, data


def test_wheel_holds_every_module_and_data_file(installed: Installed) -> None:
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    modules, data = _package_files(installed.context)
    assert modules and data
    assert not sorted(modules - names), f"modules missing from the wheel: {modules - names}"
    assert not sorted(data - names), f"data files missing from the wheel: {data - names}"
    assert any(n.startswith("migrations/versions/") and n.endswith(".py") for n in names)
    meta = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    entry = zipfile.ZipFile(installed.wheel).read(meta).decode()
    assert re.search(r"^dempc\s*=\s*app\.cli:main$", entry, re.M), entry


def test_wheel_declares_the_time_zone_data(installed: Installed) -> None:
    """The code uses zoneinfo (the feeder's local time): on a base image without the OS's tz
    database it needs the tzdata package, declared, not left to another package's needs."""
    uses = [p for top in packages() for p in (installed.context / top).rglob("*.py")
            if re.search(r"^\s*(from|import) zoneinfo", p.read_text(encoding="utf-8"), re.M)]
    if not uses:
        pytest.skip("no module uses zoneinfo")
    wheel = zipfile.ZipFile(installed.wheel)
    meta = wheel.read(next(n for n in wheel.namelist()
                           if n.endswith(".dist-info/METADATA"))).decode()
    requires = [line.split(":", 1)[1].strip() for line in meta.splitlines()
                if line.startswith("Requires-Dist:")]
    assert any(re.match(r"tzdata\b", r) and "extra ==" not in r for r in requires), requires


def test_installed_package_imports_from_the_venv_only(installed: Installed,
                                                      tmp_path: Path) -> None:
    """Every module of app/ and solver/ imports in the fresh virtualenv (a runtime
    dependency missing from pyproject fails here), from the venv, not the checkout."""
    script = (
        "import importlib, json, pkgutil, app, solver, migrations\n"
        "mods = []\n"
        "for pkg in (app, solver):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name); mods.append(m.name)\n"
        "print(json.dumps({'files': [app.__file__, solver.__file__, migrations.__file__],"
        " 'modules': mods}))\n"
    )
    done = subprocess.run([str(installed.bin / "python"), "-c", script], cwd=tmp_path,
                          env=clean_env(PYTHONTZPATH=""), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.splitlines()[-1])
    venv = installed.venv.resolve()
    for f in out["files"]:
        assert Path(f).resolve().is_relative_to(venv), f"{f} is not inside {venv}"
        assert not Path(f).resolve().is_relative_to(REPO), f
    assert {"app.cli", "app.main", "app.runtime"} <= set(out["modules"]), out["modules"]


# ----------------------------------------------------------------------------- running it


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(method: str, url: str, data: dict | None = None, token: str | None = None,
         as_json: bool = False) -> tuple[int, dict]:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    body = None
    if data is not None and as_json:
        body, headers["Content-Type"] = json.dumps(data).encode(), "application/json"
    elif data is not None:
        body = urllib.parse.urlencode(data).encode()
        headers["Content-Type"] = "application/x-www-form-urlencoded"
    req = urllib.request.Request(url, data=body, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"null")


def head_revision() -> str:
    from alembic.script import ScriptDirectory

    from app.db import alembic_config

    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def stored_revision(url: str) -> str | None:
    if url.startswith("sqlite:///"):
        with sqlite3.connect(url.removeprefix("sqlite:///")) as conn:
            return conn.execute("SELECT version_num FROM alembic_version").fetchone()[0]
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
    finally:
        engine.dispose()


def test_the_image_command_serves_from_the_wheel(installed: Installed, final: Stage,
                                                 database_url: str, tmp_path: Path) -> None:
    """The Dockerfile's ENTRYPOINT + CMD, run from the fresh virtualenv outside the
    checkout (port swapped), on SQLite or PostgreSQL: it migrates, serves, stops on SIGTERM."""
    port = free_port()
    argv = replace_option(entry_command(final), "--port", str(port))
    # Listen on loopback only here (the image listens on 0.0.0.0, checked above).
    argv = replace_option(argv, "--host", "127.0.0.1")
    image_env = {k: v for k, v in dockerfile_env(final).items()
                 if k not in ("PATH", "HOME", "DATABASE_URL")}
    env = clean_env(
        **image_env,
        PATH=f"{installed.bin}{os.pathsep}{os.environ.get('PATH', '')}",
        DATABASE_URL=database_url,
        DEMPC_OPERATOR_CLIENT_ID=OPERATOR_ID,
        DEMPC_OPERATOR_CLIENT_SECRET=OPERATOR_SECRET,
        PYTHONTZPATH="",  # no system tz database, as on a slim base: tzdata must be installed
    )
    workdir = tmp_path / "work"
    workdir.mkdir()
    assert shutil.which(argv[0], path=env["PATH"]) == str(installed.bin / argv[0])
    log_path = tmp_path / "service.log"
    base = f"http://127.0.0.1:{port}"
    with log_path.open("w") as log:
        proc = subprocess.Popen(argv, cwd=workdir, env=env, stdout=log,
                                stderr=subprocess.STDOUT)
    try:
        t0 = time.monotonic()
        status = None
        while time.monotonic() - t0 < START_TIMEOUT_S:
            assert proc.poll() is None, (f"the service exited with {proc.returncode}:\n"
                                         + log_path.read_text())
            try:
                status, health = http("GET", f"{base}/healthz")
                if status == 200:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.25)
        started_s = time.monotonic() - t0
        assert status == 200, f"/healthz did not answer 200 in {START_TIMEOUT_S} s:\n" + (
            log_path.read_text())
        print(f"test_container: /healthz answered after {started_s:.1f} s")
        assert health["database"] and health["solver"], health

        # The image's HEALTHCHECK command itself (its port swapped), with the venv's python.
        check = [a.replace(":8000/", f":{port}/") for a in healthcheck_argv(final)]
        done = subprocess.run(check, cwd=workdir, env=env, capture_output=True, text=True,
                              timeout=30)
        assert done.returncode == 0, done.stderr

        # Migrated: the head revision is stored, the operator was created and signs in.
        assert stored_revision(database_url) == head_revision()
        status, tok = http("POST", f"{base}/v1/auth/token", {
            "grant_type": "client_credentials", "client_id": OPERATOR_ID,
            "client_secret": OPERATOR_SECRET})
        assert status == 200, tok
        token = tok["access_token"]
        status, market = http("GET", f"{base}/v1/market", token=token)
        assert status == 200, market
        assert market["feeder_id"] == "lebanon13" and market["suspended"] is False, market
        status, created = http("POST", f"{base}/v1/participants",
                               {"name": "container test", "bus": 6}, token=token,
                               as_json=True)
        assert status == 201, created

        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running {STOP_TIMEOUT_S} s after SIGTERM:\n"
                        + log_path.read_text())
        print(f"test_container: stopped {time.monotonic() - t0:.1f} s after SIGTERM")
        # uvicorn shuts down gracefully, then re-raises the signal it caught (so the
        # container's exit status says it was terminated: 143).
        assert code in (0, -signal.SIGTERM), (f"exit code {code} after SIGTERM:\n"
                                              + log_path.read_text())
        logged = log_path.read_text()
        assert "Application shutdown complete" in logged, logged
        # Stopped: the HEALTHCHECK now fails.
        done = subprocess.run(check, cwd=workdir, env=env, capture_output=True, timeout=30)
        assert done.returncode != 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
