"""One connection layer for every command: the options, the endpoints they end at, and the one
line a session that cannot open ends in.

The rules (connection/settings.py): an endpoint on the command line replaces the file's, the
file's are kept otherwise, and loopback is the default for neither; tools are clients, the
coordinator a router unless told to join one.  The real cases run real commands and real Zenoh
routers on free loopback ports: a swarm, a dispatcher and a watch given only ``--config`` reach
the coordinator the file names, and a refused login is one line naming the endpoint and the user.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from chronofleet.connection import DEFAULT_ENDPOINT, ConnectionSettings, Role, SessionError, add_connection_options, session_config
from chronofleet.connection.config import config_value, endpoints_of
from chronofleet.connection.zenoh_log import check_zenoh_log_spec
from chronofleet.coordinator.local_fleet import LocalFleet, open_when_ready, stop_process
from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.shared.protocol import Keys

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "chronofleet.coordinator.cli", *args]


def parse(role: Role, *argv: str) -> ConnectionSettings:
    parser = argparse.ArgumentParser()
    add_connection_options(parser, role)
    return ConnectionSettings.from_args(parser.parse_args(list(argv)), role)


def write_config(path: Path, mode: str, **endpoints: list[str]) -> Path:
    doc = {"mode": mode, "scouting": {"multicast": {"enabled": False}},
           "transport": {"shared_memory": {"enabled": False}}}
    doc.update({kind: {"endpoints": list(values)} for kind, values in endpoints.items()})
    path.write_text(json.dumps(doc))
    return path


def resolved(settings: ConnectionSettings) -> tuple[str, list[str], list[str]]:
    config = settings.config()
    mode = config_value(config, "mode")
    return mode, endpoints_of(config, "listen/endpoints", mode), endpoints_of(config, "connect/endpoints", mode)


# -- the rules -------------------------------------------------------------------------------

def test_a_files_endpoints_are_kept_unless_the_command_line_names_others(tmp_path):
    file = write_config(tmp_path / "robot.json5", "client", connect=["tcp/10.0.0.5:7447"])
    assert resolved(parse(Role.CLIENT, "--config", str(file))) == ("client", [], ["tcp/10.0.0.5:7447"])
    assert resolved(parse(Role.CLIENT, "--config", str(file), "--connect", "tcp/127.0.0.1:9000")) == \
        ("client", [], ["tcp/127.0.0.1:9000"])
    assert resolved(parse(Role.CLIENT)) == ("client", [], [DEFAULT_ENDPOINT])
    empty = write_config(tmp_path / "empty.json5", "client")
    assert resolved(parse(Role.CLIENT, "--config", str(empty))) == ("client", [], [DEFAULT_ENDPOINT])


def test_a_tool_is_a_client_whatever_mode_its_file_names(tmp_path):
    file = write_config(tmp_path / "peer.json5", "peer", connect=["tcp/10.0.0.5:7447"])
    assert resolved(parse(Role.CLIENT, "--config", str(file)))[0] == "client"


def test_the_coordinator_is_the_router_unless_told_to_join_one(tmp_path):
    assert resolved(parse(Role.COORDINATOR)) == ("router", [DEFAULT_ENDPOINT], [])
    router_file = write_config(tmp_path / "coordinator.json5", "router", listen=["tcp/127.0.0.1:7500"])
    assert resolved(parse(Role.COORDINATOR, "--config", str(router_file))) == ("router", ["tcp/127.0.0.1:7500"], [])
    assert resolved(parse(Role.COORDINATOR, "--config", str(router_file), "--listen", "tcp/127.0.0.1:7501"))[1] == \
        ["tcp/127.0.0.1:7501"]
    assert resolved(parse(Role.COORDINATOR, "--connect", "tcp/127.0.0.1:7502")) == \
        ("client", [], ["tcp/127.0.0.1:7502"])
    client_file = write_config(tmp_path / "behind.json5", "client", connect=["tcp/127.0.0.1:7503"])
    assert resolved(parse(Role.COORDINATOR, "--config", str(client_file))) == ("client", [], ["tcp/127.0.0.1:7503"])
    with pytest.raises(SystemExit):  # a router or a client, not both
        parse(Role.COORDINATOR, "--listen", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2")


def test_a_router_listens_and_connects_at_once(tmp_path):
    file = write_config(tmp_path / "site.json5", "router", listen=["tcp/127.0.0.1:7600"],
                        connect=["tcp/127.0.0.1:7447"])
    assert resolved(parse(Role.ROUTER, "--config", str(file))) == \
        ("router", ["tcp/127.0.0.1:7600"], ["tcp/127.0.0.1:7447"])
    assert resolved(parse(Role.ROUTER, "--connect", "tcp/127.0.0.1:7601")) == \
        ("router", [DEFAULT_ENDPOINT], ["tcp/127.0.0.1:7601"])


def test_one_config_file_per_robot_from_a_pattern(tmp_path):
    settings = parse(Role.CLIENT, "--config", str(tmp_path / "robots" / "{robot}" / "robot.json5"))
    assert settings.per_robot
    assert settings.for_robot("r7").config_file == str(tmp_path / "robots" / "r7" / "robot.json5")
    plain = parse(Role.CLIENT, "--config", str(tmp_path / "robot.json5"))
    assert not plain.per_robot and plain.for_robot("r7") == plain


def test_bad_files_endpoints_and_log_levels_are_one_line(tmp_path):
    with pytest.raises(SessionError, match=r"--config .*none.json5: No such file"):
        parse(Role.CLIENT, "--config", str(tmp_path / "none.json5")).config()
    (tmp_path / "broken.json5").write_text("{mode: ")
    with pytest.raises(SessionError, match=r"--config .*broken.json5: "):
        parse(Role.CLIENT, "--config", str(tmp_path / "broken.json5")).config()
    with pytest.raises(SessionError, match="--connect nowhere: Endpoints must be of the form"):
        parse(Role.CLIENT, "--connect", "nowhere").config()
    with pytest.raises(SessionError, match="--zenoh-log loud: 'loud' is not LEVEL"):
        parse(Role.CLIENT, "--zenoh-log", "loud")
    assert check_zenoh_log_spec("warn,zenoh::net::routing::interceptor::access_control=trace") is None


# -- real sessions ---------------------------------------------------------------------------

def test_no_router_at_the_endpoint_says_so():
    endpoint = free_endpoint()
    with pytest.raises(SessionError) as caught:
        parse(Role.CLIENT, "--connect", endpoint).open()
    line = str(caught.value)
    assert f"cannot reach a Zenoh router at {endpoint} (nothing accepts connections there)" in line
    assert "\n" not in line


def test_a_wrong_password_is_refused_in_one_line_naming_the_endpoint_and_the_user(tmp_path):
    endpoint = free_endpoint()
    (tmp_path / "users.txt").write_text("r1:right\n")
    router = session_config(mode="router", listen=[endpoint])
    router.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(tmp_path / "users.txt")))
    with zenoh.open(router):
        for password, allowed in (("right", True), ("wrong", False)):
            doc = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
                   "transport": {"auth": {"usrpwd": {"user": "r1", "password": password}}}}
            (tmp_path / "r1.json5").write_text(json.dumps(doc))
            settings = parse(Role.CLIENT, "--config", str(tmp_path / "r1.json5"))
            if allowed:
                settings.open().close()
                continue
            with pytest.raises(SessionError) as caught:
                settings.open()
            line = str(caught.value)
            assert f"the Zenoh router at {endpoint} refused the session of user r1" in line
            assert "check user r1's password" in line and "--zenoh-log refusals" in line and "\n" not in line
        with pytest.raises(SessionError, match="refused the session of an anonymous client"):
            parse(Role.CLIENT, "--connect", endpoint).open()


@pytest.mark.slow
def test_every_tool_reaches_the_coordinator_its_config_file_names(tmp_path):
    """``swarm --config`` used to ignore the file's endpoint; ``dispatch`` and ``watch`` had no
    ``--config``.  Here the file is all they are given."""
    endpoint = free_endpoint()
    coordinator_file = write_config(tmp_path / "coordinator.json5", "router", listen=[endpoint])
    client_file = write_config(tmp_path / "client.json5", "client", connect=[endpoint])
    fleet = LocalFleet(MAP, tmp_path, step_seconds=0.1, endpoint=endpoint)
    fleet.start_coordinator("--config", str(coordinator_file), listen=False)  # the file says where it listens
    swarm = None
    try:
        swarm = subprocess.Popen(cli("swarm", "--count", "3", "--map", str(MAP), "--config", str(client_file),
                                     "--duration", "30", "--announce-timeout", "20"),
                                 cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        with open_when_ready(endpoint, timeout=30) as session:  # the daemon and the swarm are starting
            helper = Dispatcher(session, Keys())
            try:
                assert helper.wait_for_robots(3, timeout=30) == 3
            finally:
                helper.close()
        dispatch = subprocess.run(cli("dispatch", "--config", str(client_file), "--random", "3", "--seed", "2",
                                      "--timeout", "40", "--quiet"),
                                  cwd=REPO, capture_output=True, text=True, timeout=90)
        assert dispatch.returncode == 0, dispatch.stdout + dispatch.stderr
        assert "3 done" in dispatch.stdout
        watch = subprocess.run(cli("watch", "--config", str(client_file), "--once"), cwd=REPO,
                               capture_output=True, text=True, timeout=60)
        assert watch.returncode == 0, watch.stderr
        assert "r0" in watch.stdout and "r2" in watch.stdout
    finally:
        stop_process(swarm)
        fleet.stop()


# -- one definition of the options -----------------------------------------------------------

ZENOH_COMMANDS = {"coordinator": (Role.COORDINATOR, False), "router": (Role.ROUTER, False),
                  "swarm": (Role.CLIENT, True), "dispatch": (Role.CLIENT, False), "watch": (Role.CLIENT, False),
                  "audit": (Role.CLIENT, False)}
"""The commands that join a Zenoh network someone else runs (the demo starts its own, on loopback),
with their role and whether they host robots (a ``{robot}`` pattern in ``--config``)."""


def test_every_command_that_talks_zenoh_takes_the_same_connection_options():
    from chronofleet.coordinator.cli import build_parser

    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    for name, (role, per_robot) in ZENOH_COMMANDS.items():
        parser = argparse.ArgumentParser()
        add_connection_options(parser, role, per_robot=per_robot)
        reference = {a.dest: a.help for a in parser._actions if a.dest != "help"}
        assert {"config", "connect", "zenoh_log"} <= set(reference), role
        options = {a.dest: a.help for a in commands[name]._actions}
        assert {dest: options.get(dest) for dest in reference} == reference, name


def test_no_module_defines_a_connection_option_of_its_own():
    """``--config``, ``--connect``, ``--listen`` and ``--zenoh-log`` are added only by
    :func:`connection.add_connection_options`, so they mean the same in every command."""
    import ast

    defined = []
    for package in ("coordinator", "robot_client", "connection", "files"):
        for path in sorted((REPO / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                        and node.func.attr == "add_argument" and node.args \
                        and isinstance(node.args[0], ast.Constant) \
                        and node.args[0].value in ("--config", "--connect", "--listen", "--zenoh-log"):
                    defined.append(f"{path.relative_to(REPO)}:{node.lineno} {node.args[0].value}")
    assert defined and all(d.startswith("connection/settings.py:") for d in defined), defined
