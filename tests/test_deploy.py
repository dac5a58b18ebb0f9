"""Deployment: docker-compose.yml, the Dockerfile, and the router's authentication and access control.

No Docker engine runs here, so the router is ``deploy/zenoh_router.py``: a Zenoh session in router
mode opened from the very ``deploy/router.json5`` that compose mounts into ``eclipse/zenoh`` (only the
listen endpoint and the dictionary path are overridden). Clients are real sessions over TCP on
127.0.0.1 with credentials made by ``deploy/make_credentials.py``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import itertools
import json
import math
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml
from shipsync.config.scenario import load_scenario
from shipsync.nodes import graph
from shipsync.wire import contract

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
COMPOSE = REPO / "docker-compose.yml"
ROUTER_CONF = DEPLOY / "router.json5"
SCHEMA = REPO.parent / "shared" / "schemas" / "compose-spec.json"
PY = sys.executable


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"deploy_{name}", DEPLOY / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


probe = _load("probe")
make_credentials = _load("make_credentials")
zenoh_router = _load("zenoh_router")


def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))


def _ours(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The services built from this repository's image (all but the router)."""
    return {n: s for n, s in compose["services"].items() if "build" in s}


def _wait_until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# --------------------------------------------------------------------------------------------
# compose file and image
# --------------------------------------------------------------------------------------------

def test_compose_validates_against_the_compose_schema() -> None:
    if not SCHEMA.is_file():
        pytest.skip(f"Compose schema not found at {SCHEMA} (reference data outside the repository)")
    import jsonschema

    schema = json.loads(SCHEMA.read_text(encoding="utf-8"))
    validator = jsonschema.Draft7Validator(schema)
    errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(_compose())]
    assert errors == []
    # the validator does catch a typo in a service (so the check above can fail)
    broken = _compose()
    broken["services"]["controller"]["comand"] = broken["services"]["controller"].pop("command")
    assert not validator.is_valid(broken)


def test_every_command_is_a_console_script() -> None:
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    ours = _ours(_compose())
    assert ours, "no service is built from the shipsync image"
    for name, svc in ours.items():
        cmd = svc["command"]
        assert isinstance(cmd, list) and cmd, f"{name}: command must be an exec-form list"
        assert cmd[0] in scripts, f"{name}: {cmd[0]!r} is not a console script in pyproject.toml"
        module, _, func = scripts[cmd[0]].partition(":")
        assert importlib.util.find_spec(module) is not None, f"{name}: module {module} does not exist"
        assert callable(getattr(importlib.import_module(module), func, None)), f"{name}: no {module}:{func}"


class _ParsedError(Exception):
    def __init__(self, ns: Any) -> None:
        self.ns = ns


def _interpolate(text: str) -> str:
    """Compose's ``${NAME:-default}`` with the defaults (what an unconfigured host gets)."""
    import re

    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", lambda m: m.group(1), text)


def test_every_compose_command_parses_with_the_service_own_arguments(monkeypatch: pytest.MonkeyPatch) -> None:
    """Run each service's ``cli(argv)`` up to its argparse result (then stop it): a misspelt option or
    a missing argument in docker-compose.yml fails here instead of in a container."""
    import argparse

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    real_parse = argparse.ArgumentParser.parse_args

    def parse_then_stop(self: argparse.ArgumentParser, args: Any = None, namespace: Any = None) -> Any:
        raise _ParsedError(real_parse(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    for name, svc in _ours(_compose()).items():
        argv = [_interpolate(a) for a in svc["command"]]
        module, _, func = scripts[argv[0]].partition(":")
        cli = getattr(importlib.import_module(module), func)
        with pytest.raises(_ParsedError) as parsed:
            cli(argv[1:])
        ns = parsed.value.ns
        assert ns.mode == "client" and ns.connect == ["tcp/router:7447"] and ns.run_id == "fleet", name
        if getattr(ns, "scenario", None) is not None:  # a shipped scenario (package data) or a file
            assert load_scenario(ns.scenario).name, name


def test_router_image_is_pinned_to_the_python_zenoh_version() -> None:
    router = _compose()["services"]["router"]
    assert router["image"] == f"eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}"


def test_compose_mounts_the_tested_router_config_and_per_service_secrets() -> None:
    import zenoh

    compose = _compose()
    router = compose["services"]["router"]
    assert "./deploy/router.json5:/etc/zenoh/router.json5:ro" in router["volumes"]
    assert router["command"] == ["-c", "/etc/zenoh/router.json5"]
    conf = zenoh.Config.from_file(str(ROUTER_CONF))
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == "/run/secrets/zenoh_users"
    assert router["secrets"] == ["zenoh_users"]
    for name, svc in _ours(compose).items():
        # a container gets its own password and nobody else's; the user is the service name
        assert svc["secrets"] == [name], name
        assert svc["environment"]["SHIPSYNC_ZENOH_CREDENTIALS_DIR"] == "/run/secrets", name
        assert name in make_credentials.USERS, name
        assert "--connect" in svc["command"] and "client" in svc["command"], name
    declared = {k: v["file"] for k, v in compose["secrets"].items()}
    assert declared == {n: f"./deploy/secrets/{n}" for n in ["zenoh_users", *_ours(compose)]}


def test_no_credentials_enter_the_image() -> None:
    ignored = (REPO / ".dockerignore").read_text(encoding="utf-8").split()
    assert "deploy/secrets" in ignored and "deploy" in ignored
    dockerfile = (REPO / "Dockerfile").read_text(encoding="utf-8")
    copied = [line.split()[1] for line in dockerfile.splitlines() if line.startswith("COPY ")]
    assert not any(src.startswith(("deploy", ".")) and src != "./" for src in copied), copied
    assert "USER shipsync" in dockerfile


# --------------------------------------------------------------------------------------------
# router configuration
# --------------------------------------------------------------------------------------------

def test_router_config_parses_with_default_deny_and_known_users() -> None:
    import zenoh

    conf = zenoh.Config.from_file(str(ROUTER_CONF))
    assert json.loads(conf.get_json("mode")) == "router"
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    users = {u for s in acl["subjects"] for u in (s["usernames"] or [])}
    assert users == set(make_credentials.USERS)
    assert set(graph.SERVICES) <= users
    assert all(r["permission"] == "allow" for r in acl["rules"]), "deny by default, allow by rule"


def test_make_credentials_keeps_passwords_unless_forced(tmp_path: Path) -> None:
    out = tmp_path / "secrets"
    first = make_credentials.make_credentials(out)
    assert set(first) == set(make_credentials.USERS) and len(set(first.values())) == len(first)
    assert (out.stat().st_mode & 0o777) == 0o700
    lines = (out / make_credentials.DICTIONARY).read_text(encoding="utf-8").splitlines()
    assert lines == [f"{u}:{(out / u).read_text(encoding='utf-8')}" for u in make_credentials.USERS]
    assert make_credentials.make_credentials(out) == first  # a re-run locks nobody out
    forced = make_credentials.make_credentials(out, force=True)
    assert all(forced[u] != first[u] for u in first)
    (out / "controller").write_text("bad:password", encoding="utf-8")
    with pytest.raises(make_credentials.CredentialsError, match="controller"):
        make_credentials.make_credentials(out)
    assert make_credentials.main(["--out", str(out / "controller")]) == 2  # a file, not a directory


@pytest.mark.slow
def test_router_runner_rejects_a_bad_config_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "router.json5"
    bad.write_text("{ mode: 'router', access_control: { enabled: true, default_permission: 'maybe' } }",
                   encoding="utf-8")
    p = subprocess.run([PY, str(DEPLOY / "zenoh_router.py"), "-c", str(bad)], capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.startswith(f"zenoh_router: error: {bad}:") and p.stderr.count("\n") == 1, p.stderr
    p = subprocess.run([PY, str(DEPLOY / "zenoh_router.py"), "--dictionary", str(tmp_path / "missing")],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "does not exist" in p.stderr


@dataclass
class Router:
    endpoint: str
    zid: str
    creds: Path
    run_id: str

    def client(self, user: str | None, password: str | None = None) -> Any:
        import zenoh

        if user is not None and password is not None:  # explicit (possibly wrong) password
            pw_file = self.creds.parent / f"given-{user}"
            pw_file.write_text(password, encoding="utf-8")
            return zenoh.open(probe.client_config([self.endpoint], user, pw_file))
        pw = self.creds / user if user is not None else None
        return zenoh.open(probe.client_config([self.endpoint], user, pw))

    def key(self, suffix: str) -> str:
        return contract.key(self.run_id, suffix)


@pytest.fixture(scope="module")
def router(free_port: Callable[[], int], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    creds = tmp_path_factory.mktemp("deploy") / "secrets"
    subprocess.run([PY, str(DEPLOY / "make_credentials.py"), "--out", str(creds)], check=True,
                   capture_output=True, timeout=30)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([PY, str(DEPLOY / "zenoh_router.py"), "-c", str(ROUTER_CONF),
                             "--listen", endpoint, "--dictionary", str(creds / "zenoh_users")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # "ready <zid>" once listening, or EOF if it failed
        assert line.startswith("ready "), f"router did not start: {line!r} {proc.stderr.read() if proc.stderr else ''}"
        yield Router(endpoint, line.split()[1], creds, f"acl{proc.pid}")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0, "router must exit cleanly on SIGTERM"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


class Inbox:
    """Thread-safe record of (key, payload) received by a subscriber."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: Any) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def count(self, key: str | None = None, payload_prefix: bytes = b"") -> int:
        with self._lock:
            return sum(1 for k, p in self.items if (key is None or k == key) and p.startswith(payload_prefix))


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_router_opens_and_an_authenticated_client_joins_it(router: Router) -> None:
    with router.client("controller") as s:
        assert [str(z) for z in s.info.routers_zid()] == [router.zid]


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_controller_command_reaches_the_plant(router: Router) -> None:
    n = 50
    cmd = router.key(contract.CMD.format(ship="supply"))
    inbox = Inbox()
    with router.client("plant-supply") as plant, router.client("controller") as ctl:
        sub = plant.declare_subscriber(cmd, inbox)
        _wait_until(lambda: (ctl.put(cmd, b"sync"), inbox.count(cmd, b"sync") > 0)[1], 5, "route to plant")
        for i in range(n):
            ctl.put(cmd, f"cmd {i}".encode())
        _wait_until(lambda: inbox.count(cmd, b"cmd ") == n, 5, f"{n} commands at the plant")
        got = [p for k, p in inbox.items if p.startswith(b"cmd ")]
        assert got == [f"cmd {i}".encode() for i in range(n)]
        sub.undeclare()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_unauthorized_puts_on_the_command_key_reach_nobody(router: Router) -> None:
    n = 20
    cmd = router.key(contract.CMD.format(ship="supply"))
    at_plant, at_logger = Inbox(), Inbox()
    intruders = [u for u in make_credentials.USERS if u != "controller"]
    with router.client("plant-supply") as plant, router.client("logger") as logger, \
            router.client("controller") as ctl:
        subs = [plant.declare_subscriber(cmd, at_plant),
                logger.declare_subscriber(router.key("**"), at_logger)]
        _wait_until(lambda: (ctl.put(cmd, b"sync"), at_plant.count(cmd, b"sync") > 0)[1], 5, "route")
        for user in intruders:
            with router.client(user) as s:
                # the intruder's session is up and routed both ways: it receives the controller's commands
                at_intruder = Inbox()
                isub = s.declare_subscriber(cmd, at_intruder)
                _wait_until(lambda a=at_intruder: (ctl.put(cmd, b"sync"), a.count(cmd, b"sync") > 0)[1], 5,
                            f"route to {user}")
                for i in range(n):
                    s.put(cmd, f"forged {user} {i}".encode())
                # a controller put sent after the forged ones arrives, so the forged ones had their chance
                marker = f"marker {user}".encode()
                ctl.put(cmd, marker)
                _wait_until(lambda marker=marker: at_plant.count(cmd, marker) == 1, 5, "controller marker")
                time.sleep(0.1)
                isub.undeclare()
        assert at_plant.count(cmd, b"forged") == 0, "a forged command reached the plant"
        assert at_logger.count(cmd, b"forged") == 0, "a forged command reached a reader"
        assert at_plant.count(cmd, b"marker") == len(intruders)
        for sub in subs:
            sub.undeclare()


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_without_access_control_the_same_forged_puts_do_arrive(free_port: Callable[[], int], router: Router) -> None:
    """Control for the test above: the 0 of N is the access control's doing, not the test's."""
    import zenoh

    conf = zenoh_router.router_config(ROUTER_CONF, [f"tcp/127.0.0.1:{free_port()}"],
                                      router.creds / "zenoh_users")
    conf.insert_json5("access_control/enabled", "false")
    n = 20
    with zenoh.open(conf) as r2:
        open_router = Router(json.loads(conf.get_json("listen/endpoints"))[0], str(r2.zid()), router.creds,
                             router.run_id)
        cmd = open_router.key(contract.CMD.format(ship="supply"))
        inbox = Inbox()
        with open_router.client("plant-supply") as plant, open_router.client("sensor-main") as intruder:
            sub = plant.declare_subscriber(cmd, inbox)
            _wait_until(lambda: (intruder.put(cmd, b"sync"), inbox.count(cmd, b"sync") > 0)[1], 5, "route")
            for i in range(n):
                intruder.put(cmd, f"forged {i}".encode())
            _wait_until(lambda: inbox.count(cmd, b"forged") == n, 5, f"{n} forged commands")
            sub.undeclare()


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_a_client_without_valid_credentials_cannot_connect(router: Router) -> None:
    import zenoh

    for user, password in [(None, None), ("controller", "wrong-password"), ("nobody", "whatever")]:
        with pytest.raises(zenoh.ZError):
            router.client(user, password).close()
    real = (router.creds / "controller").read_text(encoding="utf-8")
    with router.client("controller", real) as s:  # same path, right password: accepted
        assert [str(z) for z in s.info.routers_zid()] == [router.zid]


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_probe_reports_a_refused_login(router: Router, tmp_path: Path) -> None:
    wrong = tmp_path / "wrong"
    wrong.write_text("not-the-password", encoding="utf-8")
    p = subprocess.run([PY, str(DEPLOY / "probe.py"), "sub", "--connect", router.endpoint, "--user", "logger",
                        "--password-file", str(wrong), "--key", router.key("**"), "--duration", "1"],
                       capture_output=True, text=True, timeout=20)
    assert p.returncode == 1 and p.stderr.startswith("probe: refused:") and "as logger" in p.stderr, p.stderr


def _allowed_puts(user: str) -> set[str]:
    """The bus contract's publishers (docs/DESIGN.md), independent of the router file under test."""
    data = {
        "plant-main": ["state/main", "pose/main"], "plant-supply": ["state/supply", "pose/supply"],
        "sensor-main": ["meas/main"], "sensor-supply": ["meas/supply"], "observer": ["est"],
        "controller": ["cmd/supply", "mode"], "helm": ["cmd/main"], "monitor": ["safety"], "clock": ["clock/tick"],
    }
    if user == "launcher":
        return {contract.TICK}  # shipsync up announces a real-time run's start
    if user not in graph.SERVICES:
        return set()  # read-only tooling users
    allowed = {*data.get(user, []), contract.HEALTH.format(service=user), f"{contract.FAULTS}/{user}"}
    if user in graph.STEPPED:
        allowed.add(contract.ACK.format(service=user))
    return allowed


def _all_keys() -> list[str]:
    keys = [f"{k}/{ship}" for k in ("state", "pose", "meas", "cmd") for ship in contract.SHIPS]
    keys += [contract.EST, contract.MODE, contract.SAFETY, contract.TICK, contract.FAULTS]
    keys += [contract.HEALTH.format(service=s) for s in graph.SERVICES]
    keys += [f"{contract.FAULTS}/{s}" for s in graph.SERVICES]  # shared/engine/faults.py's FaultEvent keys
    keys += [contract.ACK.format(service=s) for s in graph.STEPPED]
    return keys


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_each_user_may_put_exactly_its_contract_keys(router: Router) -> None:
    inbox = Inbox()
    keys = _all_keys()
    with router.client("logger") as logger, router.client("controller") as ctl:
        sub = logger.declare_subscriber(router.key("**"), inbox)
        mode = router.key(contract.MODE)
        _wait_until(lambda: (ctl.put(mode, b"sync"), inbox.count(mode, b"sync") > 0)[1], 5, "route")
        for user in make_credentials.USERS:
            with router.client(user) as s:
                for suffix in keys:
                    s.put(router.key(suffix), f"by {user}".encode())
                marker = f"done {user}".encode()
                ctl.put(mode, marker)
                _wait_until(lambda marker=marker: inbox.count(mode, marker) == 1, 5, f"marker after {user}")
                time.sleep(0.1)
        sub.undeclare()
    root = router.key("")
    for user in make_credentials.USERS:
        tag = f"by {user}".encode()
        got = {k[len(root):] for k, p in inbox.items if p == tag}
        assert got == _allowed_puts(user), user


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_liveliness_tokens_only_for_ones_own_service(router: Router) -> None:
    import zenoh

    seen: list[tuple[str, str]] = []
    lock = threading.Lock()

    def on_token(sample: Any) -> None:
        with lock:
            seen.append((str(sample.key_expr), "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"))

    alive = router.key(contract.ALIVE.format(service="controller"))
    with router.client("launcher") as la:
        lsub = la.liveliness().declare_subscriber(router.key("alive/*"), on_token)
        with router.client("sensor-main") as impostor, router.client("controller") as ctl:
            fake = impostor.liveliness().declare_token(alive)
            own = impostor.liveliness().declare_token(router.key(contract.ALIVE.format(service="sensor-main")))
            _wait_until(lambda: len(seen) >= 1, 5, "sensor-main's own token")
            real = ctl.liveliness().declare_token(alive)
            _wait_until(lambda: (alive, "PUT") in seen, 5, "controller's token")
            want = {alive, router.key("alive/sensor-main")}
            replies: set[str] = set()

            def tokens_are_wanted() -> bool:
                # asked again until the router answers (under load a first query can come back empty);
                # an admitted impostor token would be in every answer, so this still fails on it
                replies.clear()
                replies.update(str(r.ok.key_expr) for r in la.liveliness().get(router.key("alive/*"), timeout=2.0)
                               if r.ok is not None)
                return replies == want

            _wait_until(tokens_are_wanted, 10, "the liveliness query's answer")
            assert replies == want
            real.undeclare()
            # the impostor's token for the same key never counted: the controller is gone
            _wait_until(lambda: (alive, "DELETE") in seen, 5, "controller's token withdrawn")
            for t in (fake, own):
                t.undeclare()
        lsub.undeclare()
    with lock:
        assert [k for k, kind in seen if kind == "PUT"].count(alive) == 1


# --------------------------------------------------------------------------------------------
# the services' own bus options against the router, and the TLS option
# --------------------------------------------------------------------------------------------

def _bus_opts(argv: list[str], service: str) -> Any:
    import argparse

    from shipsync.runtime import bus

    parser = argparse.ArgumentParser()
    bus.add_bus_arguments(parser)
    return bus.bus_options(parser.parse_args(argv), service=service)


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_services_find_their_credentials_the_way_compose_provides_them(
        router: Router, monkeypatch: pytest.MonkeyPatch) -> None:
    """As in docker-compose.yml: SHIPSYNC_ZENOH_CREDENTIALS_DIR, user = service name, client mode."""
    from shipsync.runtime import bus

    monkeypatch.setenv(bus.ENV_CREDENTIALS_DIR, str(router.creds))
    monkeypatch.delenv(bus.ENV_USER, raising=False)
    monkeypatch.delenv(bus.ENV_PASSWORD_FILE, raising=False)
    argv = ["--mode", "client", "--connect", router.endpoint, "--run-id", router.run_id]
    cmd = router.key(contract.CMD.format(ship="supply"))
    inbox = Inbox()
    with bus.open_session(_bus_opts(argv, "plant-supply")) as plant, \
            bus.open_session(_bus_opts(argv, "controller")) as ctl:
        assert [str(z) for z in plant.info.routers_zid()] == [router.zid]
        sub = plant.declare_subscriber(cmd, inbox)
        _wait_until(lambda: (ctl.put(cmd, b"ok"), inbox.count(cmd, b"ok") > 0)[1], 5, "controller to plant")
        sub.undeclare()
    monkeypatch.delenv(bus.ENV_CREDENTIALS_DIR)
    with pytest.raises(bus.BusError, match="cannot open the bus"):
        bus.open_session(_bus_opts(argv, "controller")).close()


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]


def _make_ca(where: Path) -> None:
    """A throw-away CA (``ca.crt``, ``ca.key``) in ``where``; skips the test without openssl."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make a throw-away CA and certificates")
    _openssl("req", "-x509", *_EC, "-keyout", "ca.key", "-out", "ca.crt", "-days", "1",
             "-subj", "/CN=shipsync test CA", cwd=where)


def _make_cert(where: Path, name: str, cn: str = "localhost") -> None:
    """``NAME.crt``/``NAME.key`` signed by ``where``'s CA, valid for localhost and 127.0.0.1."""
    _openssl("req", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}", cwd=where)
    (where / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n", encoding="utf-8")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", f"{name}.crt", "-days", "1", "-extfile", "san.ext", cwd=where)


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_tls_option_encrypts_the_link_and_keeps_access_control(free_port: Callable[[], int], router: Router,
                                                               tmp_path: Path) -> None:
    """docs/DEPLOY.md's TLS recipe: the router file plus listen/tls overrides, deploy/client-tls.json5."""
    import zenoh
    from shipsync.runtime import bus

    _make_ca(tmp_path)
    _make_cert(tmp_path, "router")

    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf = zenoh_router.router_config(ROUTER_CONF, [endpoint], router.creds / "zenoh_users")
    conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(tmp_path / "router.crt")))
    conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(tmp_path / "router.key")))
    client_tls = tmp_path / "client-tls.json5"
    client_tls.write_text((DEPLOY / "client-tls.json5").read_text(encoding="utf-8").replace(
        "/run/secrets/zenoh_ca.crt", str(tmp_path / "ca.crt")), encoding="utf-8")

    def opts(user: str, *, config: Path | None = client_tls, ep: str = endpoint) -> Any:
        argv = ["--connect", ep, "--run-id", router.run_id, "--user", user,
                "--password-file", str(router.creds / user)]
        return _bus_opts(argv + (["--config", str(config)] if config else ["--mode", "client"]), user)

    cmd = router.key(contract.CMD.format(ship="supply"))
    n = 20
    with zenoh.open(conf) as tls_router:
        with pytest.raises(bus.BusError):  # no CA configured: the router's certificate is not trusted
            bus.open_session(opts("controller", config=None)).close()
        with pytest.raises(bus.BusError):  # plain TCP to the TLS port
            bus.open_session(opts("controller", ep=endpoint.replace("tls/", "tcp/"))).close()
        inbox = Inbox()
        with bus.open_session(opts("plant-supply")) as plant, bus.open_session(opts("controller")) as ctl, \
                bus.open_session(opts("helm")) as intruder:
            assert [str(z) for z in ctl.info.routers_zid()] == [str(tls_router.zid())]
            sub = plant.declare_subscriber(cmd, inbox)
            _wait_until(lambda: (ctl.put(cmd, b"sync"), inbox.count(cmd, b"sync") > 0)[1], 5, "route")
            for i in range(n):
                intruder.put(cmd, f"forged {i}".encode())
                ctl.put(cmd, f"cmd {i}".encode())
            _wait_until(lambda: inbox.count(cmd, b"cmd ") == n, 5, f"{n} commands over TLS")
            time.sleep(0.1)
            assert inbox.count(cmd, b"forged") == 0
            sub.undeclare()


def _router_runner(*args: str) -> subprocess.Popen[str]:
    """``deploy/zenoh_router.py ARGS``, once it printed ``ready`` (the caller stops it, by pid)."""
    proc = subprocess.Popen([PY, str(DEPLOY / "zenoh_router.py"), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("ready "):
        proc.kill()
        _, err = proc.communicate(timeout=10)
        raise AssertionError(f"router did not start: {line!r} {err}")
    return proc


def _stop_runner(proc: subprocess.Popen[str]) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_router_runner_serves_tls_and_mutual_tls(free_port: Callable[[], int], router: Router,
                                                 tmp_path: Path) -> None:
    """``zenoh_router.py --tls-cert/--tls-key [--tls-ca]``: a TLS client with the CA (and, for mutual TLS,
    a certificate of its own) logs in and its command reaches the plant; without them it is refused."""
    from shipsync.runtime import bus

    _make_ca(tmp_path)
    _make_cert(tmp_path, "router")
    _make_cert(tmp_path, "client", cn="controller")
    ca_only = {"root_ca_certificate": str(tmp_path / "ca.crt")}
    with_cert = {**ca_only, "enable_mtls": True, "connect_certificate": str(tmp_path / "client.crt"),
                 "connect_private_key": str(tmp_path / "client.key")}
    configs = {}
    for name, tls in (("ca-only", ca_only), ("with-cert", with_cert)):
        configs[name] = tmp_path / f"{name}.json5"
        configs[name].write_text(json.dumps({"mode": "client", "scouting": {"multicast": {"enabled": False}},
                                             "transport": {"link": {"tls": tls}}}), encoding="utf-8")
    cmd = router.key(contract.CMD.format(ship="supply"))
    for mtls in (False, True):
        endpoint = f"tls/127.0.0.1:{free_port()}"
        extra = ["--tls-ca", str(tmp_path / "ca.crt")] if mtls else []
        proc = _router_runner("--listen", endpoint, "--dictionary", str(router.creds / "zenoh_users"),
                              "--tls-cert", str(tmp_path / "router.crt"), "--tls-key", str(tmp_path / "router.key"),
                              *extra)
        try:
            def opts(user: str, config: str, ep: str = endpoint) -> Any:
                return _bus_opts(["--config", str(configs[config]), "--connect", ep, "--run-id", router.run_id,
                                  "--user", user, "--password-file", str(router.creds / user)], user)

            client = "with-cert" if mtls else "ca-only"
            with pytest.raises(bus.BusError):  # plain TCP to the TLS port
                bus.open_session(opts("controller", client, endpoint.replace("tls/", "tcp/"))).close()
            if mtls:
                with pytest.raises(bus.BusError):  # the router's CA, but no certificate of its own
                    bus.open_session(opts("controller", "ca-only")).close()
            inbox = Inbox()
            with bus.open_session(opts("plant-supply", client)) as plant, \
                    bus.open_session(opts("controller", client)) as ctl:
                sub = plant.declare_subscriber(cmd, inbox)
                _wait_until(lambda c=ctl, i=inbox: (c.put(cmd, b"tls"), i.count(cmd, b"tls") > 0)[1], 10,
                            f"a command over {'mutual ' if mtls else ''}TLS")
                sub.undeclare()
        finally:
            assert _stop_runner(proc) == 0, "router must exit cleanly on SIGTERM"


def test_router_runner_names_a_missing_tls_file_in_one_line(tmp_path: Path) -> None:
    crt = tmp_path / "router.crt"
    crt.write_text("not used: the key is missing", encoding="utf-8")
    cases = [(["--tls-cert", str(crt), "--tls-key", str(tmp_path / "nokey")], "TLS private key"),
             (["--tls-cert", str(tmp_path / "nocrt"), "--tls-key", str(crt)], "TLS certificate"),
             (["--tls-cert", str(crt), "--tls-key", str(crt), "--tls-ca", str(tmp_path / "noca")], "TLS CA"),
             (["--tls-cert", str(crt)], "go together"), (["--tls-ca", str(crt)], "go together")]
    for args, what in cases:
        p = subprocess.run([PY, str(DEPLOY / "zenoh_router.py"), "--listen", "tls/127.0.0.1:0", *args],
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 2 and p.stdout == "", (args, p.stderr)
        assert p.stderr.startswith("zenoh_router: error:") and p.stderr.count("\n") == 1, p.stderr
        assert what in p.stderr, (what, p.stderr)


# --------------------------------------------------------------------------------------------
# a whole run through the router
# --------------------------------------------------------------------------------------------

def _shipsync(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> None:
    import os

    full = dict(os.environ, **(env or {}))
    p = subprocess.run([PY, "-m", "shipsync", *args], cwd=REPO, env=full, capture_output=True, text=True,
                       timeout=timeout)
    assert p.returncode == 0, f"shipsync {' '.join(args)} exited {p.returncode}:\n{p.stderr[-3000:]}"


def _metrics(out: Path) -> dict[str, Any]:
    return json.loads((out / "metrics.json").read_text(encoding="utf-8"))


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_lockstep_run_through_the_router_equals_peer_to_peer(router: Router, tmp_path: Path) -> None:
    """``shipsync up`` with every service a client of the access-controlled router, each logged in as
    itself, takes the very trajectory of the peer-to-peer run and of ``shipsync sim``: same digest."""
    from shipsync.runtime import bus

    duration = "150"  # the supply ship starts 45 m off station and has converged by then
    via = tmp_path / "via-router"
    _shipsync("up", "shared/scenarios/paper.toml", "--clock", "lockstep", "--duration", duration, "--viewer", "none",
              "--mode", "client", "--connect", router.endpoint, "--out", str(via),
              env={bus.ENV_CREDENTIALS_DIR: str(router.creds)})
    p2p = tmp_path / "peer-to-peer"
    _shipsync("up", "shared/scenarios/paper.toml", "--clock", "lockstep", "--duration", duration, "--viewer", "none",
              "--no-logger", "--out", str(p2p))
    sim = tmp_path / "sim"
    _shipsync("sim", "shared/scenarios/paper.toml", "--duration", duration, "--out", str(sim), "--no-report",
              "--no-mcap", "--quiet")
    m_via, m_p2p, m_sim = _metrics(via), _metrics(p2p), _metrics(sim)
    assert m_via["steps"] == m_sim["steps"] == 1501
    assert m_via["state_digest"] == m_p2p["state_digest"] == m_sim["state_digest"]
    assert m_via["final_error_xy_m"] < 1.0, m_via
    assert (via / "run.mcap").stat().st_size > 0  # the logger recorded through the router too
    print(f"lockstep via router: digest {m_via['state_digest'][:16]}, final error {m_via['final_error_xy_m']:.3f} m, "
          f"wall {m_via['wall_s']:.2f} s (peer-to-peer {m_p2p['wall_s']:.2f} s)")


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_realtime_run_through_the_router_converges(router: Router, tmp_path: Path) -> None:
    """Real time (5× faster than the wall clock, so that the test stays short): the run goes through
    and the supply ship converges as in one process, within 1.5 m (real time is not bit-exact: a
    late message shifts a step by a tick; on a loaded 2-core machine that happens)."""
    from shipsync.runtime import bus

    via = tmp_path / "via-router"
    _shipsync("up", "shared/scenarios/paper.toml", "--clock", "realtime", "--speed", "5", "--duration", "150",
              "--allow-overruns", "--viewer", "none", "--no-logger", "--mode", "client", "--connect", router.endpoint,
              "--out", str(via), env={bus.ENV_CREDENTIALS_DIR: str(router.creds)})
    sim = tmp_path / "sim"
    _shipsync("sim", "shared/scenarios/paper.toml", "--duration", "150", "--out", str(sim), "--no-report",
              "--no-mcap", "--quiet")
    m_via, m_sim = _metrics(via), _metrics(sim)
    assert m_via["steps"] >= 0.95 * m_sim["steps"], m_via
    assert m_via["final_error_xy_m"] < 2.0, m_via
    assert abs(m_via["final_error_xy_m"] - m_sim["final_error_xy_m"]) < 1.5, (m_via, m_sim)
    assert abs(m_via["min_separation_m"] - m_sim["min_separation_m"]) < 2.0, (m_via, m_sim)
    print(f"real time via router: final error {m_via['final_error_xy_m']:.3f} m "
          f"(sim {m_sim['final_error_xy_m']:.3f} m), {m_via['steps']}/{m_sim['steps']} steps paired")


def _compose_argv(svc: dict[str, Any], env: dict[str, str]) -> list[str]:
    """A compose service's command as this host would run it: ``${NAME:-default}`` from ``env``, the
    console script from this venv."""
    import re

    argv = [re.sub(r"\$\{([A-Z_]+):-([^}]*)\}", lambda m: env.get(m.group(1), m.group(2)), a) for a in svc["command"]]
    return [str(Path(PY).parent / argv[0]), *argv[1:]]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_compose_deployment_resumes_a_crashed_plant_from_the_clocks_kept_states(router: Router,
                                                                                 tmp_path: Path) -> None:
    """docker-compose.yml's own commands, each service its own process and Zenoh client of the
    access-controlled router (no ``shipsync up``: compose has no launcher), real time at 2×: the supply
    ship's plant crashes at 12 s and is started again as compose's ``restart: on-failure`` would. It asks
    the bus for its ship's last state, the clock (``--keep-states``) answers through the router's ACL, and
    the ship goes on from where it was: no step in the recorded positions larger than the restart's gap
    allows (starting over from the scenario's initial state would jump 45 m)."""
    import os

    from shipsync.log.mcaplog import Recording

    run_id = f"compose{os.getpid()}"
    out = tmp_path / "rec"
    env = {"SHIPSYNC_ROUTER": router.endpoint, "SHIPSYNC_RUN_ID": run_id, "SHIPSYNC_SCENARIO": "paper"}
    penv = dict(os.environ, SHIPSYNC_ZENOH_CREDENTIALS_DIR=str(router.creds))
    penv.pop("SHIPSYNC_PARENT_PID", None)
    timing = ["--duration", "40", "--speed", "2"]
    procs: dict[str, subprocess.Popen[str]] = {}

    def start(name: str, extra: list[str]) -> subprocess.Popen[str]:
        svc = _ours(_compose())[name]
        argv = _compose_argv(svc, env)
        if name == "logger":
            argv = [a.replace(f"/data/{run_id}", str(out)) for a in argv]
        elif name == "clock":
            argv = [a if a != "logger,viewer" else "logger" for a in argv]  # no viewer in this test
        p = subprocess.Popen([*argv, *extra], env=penv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, cwd=tmp_path)
        procs[name if name not in procs else f"{name}-again"] = p
        return p

    try:
        start("logger", [])
        for name in ("plant-main", "sensor-main", "sensor-supply", "observer", "controller", "helm", "monitor"):
            start(name, timing)
        crashing = start("plant-supply", [*timing, "--crash-at", "12"])
        start("clock", timing)
        assert crashing.wait(timeout=90) != 0  # it killed itself at 12 s of sim time
        crashing.communicate()
        again = start("plant-supply", timing)  # compose's restart: the same command
        for name, p in procs.items():
            if name not in ("logger", "plant-supply"):
                assert p.wait(timeout=90) == 0, f"{name}: {p.communicate()[1][-2000:]}"
        _, err = again.communicate(timeout=30)
        assert again.returncode == 0, err[-2000:]
        assert "resumed at tick" in err, err[-2000:]
        assert "no state keeper" not in err
        procs["logger"].send_signal(signal.SIGTERM)
        assert procs["logger"].wait(timeout=30) == 0
        with Recording(out / "run.mcap") as rec:
            states = [contract.decode("ShipState", m.data) for m in rec.messages(suffixes=("state/supply",))]
            pos = [(st.stamp, st.eta[0], st.eta[1]) for st in states]
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.communicate()
    assert pos and pos[-1][0] > 30.0
    steps = [(t1 - t0, math.hypot(x1 - x0, y1 - y0)) for (t0, x0, y0), (t1, x1, y1) in itertools.pairwise(pos)]
    worst = max(d for _, d in steps)
    gap = max(dt for dt, _ in steps)  # the restart's: the states the plant did not put meanwhile
    # at most a few m/s (the ship's speed, 2.5 m/s and its approach) over the gap: never the 45 m back to
    # the initial state
    assert worst <= 4.0 * gap + 1.0, (worst, gap)
    assert gap > 0.5  # the crash did happen and cost states
