"""A deployment made by ``chronofleet deploy``, over real TLS connections on loopback.

One fleet as the issue asks for it: the coordinator, a router for a second site, 20 robots (14
at the coordinator, 6 behind the site router, each with its own certificate and session), a
dispatcher and an observer, with mutual TLS and the generated access-control lists.  The
certificates are made at test time; nothing leaves 127.0.0.1.

* Sessions the routers must refuse: no client certificate, a certificate without
  ``enable_mtls`` (the old deploy/robot.json5), a certificate from a rogue CA, plain ``tcp/`` to
  the TLS port, and (password deployments) a wrong password.  Each is one line naming the
  endpoint and the identity, and the coordinator's Zenoh log says why.
* Impersonation: with robot r00's own, valid certificate an attacker tries to publish r01's
  progress, hold a ghost robot's token, announce as another robot, read r01's plans, the
  timeline and the status, put tasks and answer map queries.  Every attempt has a positive
  control through the same path (r01's own progress reaches the observer, a dispatcher's task
  gets its statuses, ...), so "nothing arrived" means denied, not slow; the test fails if any
  attempt gets through.
* The fleet still works: 20 random tasks all done, a clean timeline audit (the dispatcher's)
  and a clean audit of what the robots did (the swarm's recording).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import pytest
import yaml
import zenoh

from chronofleet.connection import ConnectionSettings, SessionError
from chronofleet.coordinator.local_fleet import FleetProcess, LocalFleet, stop_process
from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.shared import protocol
from chronofleet.shared.protocol import Announce, Keys, TaskRequest, encode, numbered_ids

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"
FLEET = "sec"
KEYS = Keys(FLEET)
STEP = "0.1"
WAIT = 20.0
RUNNING = 20
IDS = numbered_ids("r", RUNNING)  # r00 .. r19, as the swarm names them
COORDINATOR_ROBOTS = IDS[:14] + ["r20"]  # r20: in the fleet, never started (a ghost)
SITE_ROBOTS = IDS[14:]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "chronofleet.coordinator.cli", *args]


def deploy(folder: Path, auth: str, coordinator_port: int, site_port: int | None = None,
           robots: list[str] = COORDINATOR_ROBOTS) -> Path:
    doc = {"fleet": FLEET, "auth": auth, "coordinator": {"endpoints": [f"tls/127.0.0.1:{coordinator_port}"]},
           "robots": robots, "dispatchers": ["wms"], "observers": ["ops"]}
    if site_port is not None:
        doc["routers"] = [{"name": "site-b", "endpoints": [f"tls/127.0.0.1:{site_port}"], "robots": SITE_ROBOTS}]
    folder.mkdir(parents=True)
    (folder / "fleet.yaml").write_text(yaml.safe_dump(doc))
    out = folder / "out"
    result = subprocess.run(cli("deploy", str(folder / "fleet.yaml"), "--out", str(out)), cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return out


def session(config: Path, timeout: float = WAIT) -> zenoh.Session:
    """A session with one of the deployment's identities, once its router accepts it."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return ConnectionSettings(config_file=str(config)).open()
        except SessionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def edited(config: Path, target: Path, change) -> Path:
    """A copy of a written config with ``change(doc)`` applied (the // header dropped)."""
    doc = json.loads("".join(line for line in config.read_text().splitlines(keepends=True)
                             if not line.lstrip().startswith("//")))
    change(doc)
    target.write_text(json.dumps(doc))
    return target


def wait_until(condition, what, timeout: float = WAIT):
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what() if callable(what) else what}")
        time.sleep(0.05)


class Collector:
    """Samples a subscriber received (Zenoh's thread appends; the test reads)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> set[str]:
        with self._lock:
            return {k for k, _ in self.samples}

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, p in self.samples]


@dataclass
class SecureFleet:
    out: Path
    endpoint: str
    daemon: FleetProcess
    router: subprocess.Popen
    swarm: subprocess.Popen
    record: Path
    zenoh_log: Path

    def config(self, role: str, name: str) -> Path:
        return self.out / role / name / f"{role.rstrip('s')}.json5"


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Iterator[SecureFleet]:
    folder = tmp_path_factory.mktemp("secure")
    port, site_port = free_port(), free_port()
    out = deploy(folder / "mtls", "mtls", port, site_port)
    record = folder / "run.json"
    local = LocalFleet(MAP, folder, fleet=FLEET, step_seconds=float(STEP), endpoint=f"tls/127.0.0.1:{port}")
    daemon = router = swarm = None
    try:
        # where it listens, and how, is in its config file; its log holds Zenoh's refusals
        daemon = local.start_coordinator("--config", str(out / "coordinator" / "coordinator.json5"),
                                         "--zenoh-log", "refusals", log="coordinator-zenoh.log", listen=False)
        zenoh_log = daemon.log_path
        router = subprocess.Popen(cli("router", "--config", str(out / "routers" / "site-b" / "router.json5")),
                                  cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        swarm = subprocess.Popen(cli("swarm", "--count", str(RUNNING), "--processes", "2", "--map", str(MAP),
                                     "--fleet", FLEET, "--config", str(out / "robots" / "{robot}" / "robot.json5"),
                                     "--announce-timeout", "30", "--record", str(record)),
                                 cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        running = SecureFleet(out, local.endpoint, daemon, router, swarm, record, zenoh_log)
        with session(running.config("observers", "ops"), timeout=30) as observer:
            reader = Dispatcher(observer, KEYS)
            try:
                announced = reader.wait_for_robots(RUNNING, timeout=40)
                if announced != RUNNING:
                    stop_process(swarm)
                    pytest.fail(f"{announced}/{RUNNING} robots announced; the swarm said: {swarm.stdout.read()}")
            finally:
                reader.close()
        yield running
    finally:
        stop_process(swarm)
        stop_process(router)
        stop_process(daemon)


# -- sessions the router refuses ------------------------------------------------------------

def refused(config: Path) -> str:
    with pytest.raises(SessionError) as caught:
        ConnectionSettings(config_file=str(config)).open().close()
    line = str(caught.value)
    assert "\n" not in line
    return line


def test_sessions_without_the_right_certificate_are_refused(fleet: SecureFleet, tmp_path: Path):
    robot = fleet.config("robots", "r00")
    tls = lambda doc: doc["transport"]["link"]["tls"]  # noqa: E731

    def no_certificate(doc):
        del tls(doc)["connect_certificate"], tls(doc)["connect_private_key"]

    line = refused(edited(robot, tmp_path / "no-cert.json5", no_certificate))
    assert f"the Zenoh router at {fleet.endpoint} refused the session of an anonymous client" in line
    assert "no client certificate" in line

    line = refused(edited(robot, tmp_path / "no-mtls.json5", lambda doc: tls(doc).update(enable_mtls=False)))
    assert "certificate CN r00" in line and "enable_mtls is not true" in line

    rogue = deploy(tmp_path / "rogue", "mtls", free_port())  # another CA, and a robot r00 of its own

    def rogue_identity(doc):
        tls(doc).update(connect_certificate=str(rogue / "robots/r00/r00.crt"),
                        connect_private_key=str(rogue / "robots/r00/r00.key"))

    line = refused(edited(robot, tmp_path / "rogue.json5", rogue_identity))
    assert "certificate CN r00 (issued by chronofleet sec fleet CA)" in line  # same names, another CA
    rogue_ca = edited(rogue / "robots/r00/robot.json5", tmp_path / "rogue-ca.json5",
                      lambda doc: doc["connect"].update(endpoints=[fleet.endpoint]))
    refused(rogue_ca)  # trusting the rogue CA, the client refuses the real router too

    plain = f"tcp/127.0.0.1:{fleet.endpoint.rsplit(':', 1)[1]}"
    with pytest.raises(SessionError) as caught:
        ConnectionSettings(connect=(plain,)).open().close()
    assert f"the Zenoh router at {plain} refused" in str(caught.value) and "must start with tls/" in str(caught.value)

    session(robot).close()  # the unedited config is let in
    reasons = ("peer sent no certificates", "invalid peer certificate", "received corrupt message")
    wait_until(lambda: all(r in fleet.zenoh_log.read_text() for r in reasons),
               lambda: f"the coordinator's Zenoh log to show {reasons}; it holds:\n{fleet.zenoh_log.read_text()}")


def test_a_wrong_password_is_refused(tmp_path: Path):
    port = free_port()
    out = deploy(tmp_path / "password", "password", port, robots=["r00", "r01"])
    zenoh_log = tmp_path / "zenoh.log"
    with open(zenoh_log, "w") as log:
        router = subprocess.Popen(cli("router", "--config", str(out / "coordinator/coordinator.json5"),
                                      "--zenoh-log", "refusals"), cwd=REPO, stdout=log, stderr=subprocess.DEVNULL)
    try:
        robot = out / "robots/r00/robot.json5"
        session(robot).close()  # the right password is let in (once the router is up)
        wrong = edited(robot, tmp_path / "wrong.json5",
                       lambda doc: doc["transport"]["auth"]["usrpwd"].update(password="not-it"))
        line = refused(wrong)
        assert f"the Zenoh router at tls/127.0.0.1:{port} refused the session of user r00" in line
        assert "check user r00's password" in line
        other = edited(robot, tmp_path / "other.json5",
                       lambda doc: doc["transport"]["auth"]["usrpwd"].update(user="r01"))
        refused(other)  # r00's password does not open r01's account
        wait_until(lambda: "Invalid password" in zenoh_log.read_text(), "the router's log to say why")
    finally:
        stop_process(router)


def test_under_passwords_a_robot_is_pinned_to_its_own_keys_and_the_router_logs_the_denial(tmp_path: Path):
    out = deploy(tmp_path / "password", "password", free_port(), robots=["r00", "r01"])
    zenoh_log = tmp_path / "zenoh.log"
    with open(zenoh_log, "w") as log:
        router = subprocess.Popen(cli("router", "--config", str(out / "coordinator/coordinator.json5"),
                                      "--zenoh-log", "access"), cwd=REPO, stdout=log, stderr=subprocess.DEVNULL)
    try:
        with session(out / "observers/ops/observer.json5") as observer, \
                session(out / "robots/r00/robot.json5") as r00:
            seen = Collector()
            observer.declare_subscriber(KEYS.all_robots("progress"), seen)
            time.sleep(0.3)  # the subscription reaches the router
            r00.put(KEYS.robot("r01", "progress"), b"forged by r00")
            r00.put(KEYS.robot("r00", "progress"), b"r00's own")
            wait_until(lambda: KEYS.robot("r00", "progress") in seen.keys(), "r00's own progress")
        assert seen.keys() == {KEYS.robot("r00", "progress")}
        denial = "Username(r00)+Transport(Tls)"
        wait_until(lambda: any(denial in line and f"unauthorized to Put (ingress) on {KEYS.robot('r01', 'progress')}"
                               in line for line in zenoh_log.read_text().splitlines()),
                   "the router's log to show the denied put")
    finally:
        stop_process(router)


# -- impersonation under the generated ACL --------------------------------------------------

def test_a_robot_cannot_act_for_another(fleet: SecureFleet):
    """r00's valid identity, used against r01, the ghost r20 and the fleet: every attempt denied."""
    got_through: list[str] = []
    with session(fleet.config("robots", "r00")) as attacker, \
            session(fleet.config("observers", "ops")) as observer, \
            session(fleet.config("dispatchers", "wms")) as dispatcher:
        progress = Collector()
        observer.declare_subscriber(KEYS.robot("r01", "progress"), progress)
        statuses = Collector()
        dispatcher.declare_subscriber(KEYS.all_task_status, statuses)
        stolen_plans = Collector()  # whatever reaches the attacker from others
        for key in (KEYS.robot("r01", "plan"), KEYS.all_robots("plan"), f"{KEYS.prefix}/**"):
            attacker.declare_subscriber(key, stolen_plans)

        # forged progress for r01, a token for the ghost r20, announces as r20 and r01
        forged = b"progress forged by r00"
        attacker.put(KEYS.robot("r01", "progress"), forged)
        token = attacker.liveliness().declare_token(KEYS.robot("r20", "alive"))
        for victim in ("r20", "r01"):
            hello = encode(Announce(robot=victim, node="1,1"))
            if list(attacker.get(KEYS.robot(victim, "announce"), payload=hello, timeout=2.0)):
                got_through.append(f"announce as {victim} answered")
        # tasks put by a robot and by an observer
        forged_task = encode(TaskRequest(id="forged-by-robot", goal="1,1"))
        attacker.put(KEYS.tasks, forged_task)
        observer.put(KEYS.tasks, encode(TaskRequest(id="forged-by-observer", goal="1,1")))
        # documents a robot may not read
        for key in (KEYS.timeline, KEYS.status):
            if list(attacker.get(key, timeout=2.0)):
                got_through.append(f"robot read {key}")

        # positive controls, through the same paths: r01's own progress reaches the observer, a
        # dispatcher's task for r01 gets its statuses (and r01 its plan: the task ends done)
        wait_until(lambda: any(p != forged for p in progress.payloads()), "r01's own progress at the observer")
        helper = Dispatcher(dispatcher, KEYS)
        try:
            goal = _free_goal(helper)
            helper.send([TaskRequest(id="for-r01", goal=goal, robot="r01")], rate=None)
            assert helper.wait(WAIT), "the dispatcher's task for r01 did not end"
            assert helper.watches["for-r01"].final == "done", helper.watches["for-r01"].reason
            robots = helper.query(KEYS.status)["robots"]
        finally:
            helper.close()
        # (after the controls, which read the map) a rival map: a robot answering the fleet's map queries
        def rival_map(query: zenoh.Query) -> None:
            with query:
                query.reply(KEYS.map, b"rival map")

        rival = attacker.declare_queryable(KEYS.map, rival_map)
        time.sleep(0.5)  # were it let through, its declaration would reach the router by now
        maps = [r.ok.payload.to_bytes() for r in observer.get(KEYS.map, timeout=2.0) if r.ok is not None]
        alive_r1 = list(observer.liveliness().get(KEYS.robot("r01", "alive"), timeout=2.0))
        alive_ghost = list(observer.liveliness().get(KEYS.robot("r20", "alive"), timeout=2.0))
        token.undeclare()
        rival.undeclare()

    if forged in progress.payloads():
        got_through.append("r00 published r01's progress")
    if alive_ghost:
        got_through.append("r00 declared r20's liveliness token")
    if "r20" in robots:
        got_through.append("the coordinator knows the ghost r20")
    # a session's own puts reach its own subscribers inside it, through no router: not a leak
    # (and the clock and its own keys are r00's to receive)
    stolen = sorted({key for key, payload in stolen_plans.samples if payload not in (forged, forged_task)
                     and key != KEYS.clock and not key.startswith(KEYS.robot("r00", ""))})
    if stolen:
        got_through.append(f"r00 read {stolen}")
    task_keys = {key for key, _ in statuses.samples}
    for task_id in ("forged-by-robot", "forged-by-observer"):
        if KEYS.task_status(task_id) in task_keys:
            got_through.append(f"task {task_id} was taken")
    if b"rival map" in maps or len(maps) != 1:
        got_through.append(f"map queries got {len(maps)} replies: {[m[:20] for m in maps]}")
    assert alive_r1, "positive control: r01's own token is visible to the observer"
    assert KEYS.task_status("for-r01") in task_keys, "positive control: the dispatcher's task has statuses"
    assert got_through == [], "impersonation got through: " + "; ".join(got_through)


def test_a_robot_behind_the_site_router_is_pinned_by_that_router(fleet: SecureFleet):
    """r14 connects to site-b's router, which the coordinator lets act for all of r14 .. r19:
    only site-b's own list keeps r14 off r15's keys (and off r01's)."""
    victims = ("r15", "r01")
    with session(fleet.config("robots", "r14")) as attacker, session(fleet.config("observers", "ops")) as observer:
        seen = Collector()
        for victim in (*victims, "r16"):
            observer.declare_subscriber(KEYS.robot(victim, "progress"), seen)
        time.sleep(0.3)  # the observer's subscriptions reach the site router
        for victim in victims:
            attacker.put(KEYS.robot(victim, "progress"), b"forged by r14")
        replies = list(attacker.get(KEYS.robot("r15", "announce"), payload=encode(Announce(robot="r15", node="1,1")),
                                    timeout=2.0))
        # the control: r16's own progress, through the same site router, reaches the observer
        wait_until(lambda: KEYS.robot("r16", "progress") in seen.keys(), "r16's own progress at the observer")
        wait_until(lambda: {KEYS.robot(v, "progress") for v in victims} <= seen.keys(),
                   "the victims' own progress at the observer")
    assert b"forged by r14" not in seen.payloads(), "r14 published another robot's progress through site-b"
    assert replies == [], "r14 announced as r15 through site-b"


def _free_goal(helper: Dispatcher) -> str:
    """A node no robot stands on, so r01's task is a real drive."""
    graph = protocol.graph_from_document(helper.query(KEYS.map))
    taken = {str(r.get("node")) for r in helper.query(KEYS.status)["robots"].values()}
    return next(n for n in sorted(graph.nodes) if n not in taken)


# -- the fleet still works ------------------------------------------------------------------

def test_the_secured_fleet_finishes_its_tasks_with_clean_audits(fleet: SecureFleet):
    dispatch = subprocess.run(cli("dispatch", "--fleet", FLEET, "--config", str(fleet.config("dispatchers", "wms")),
                                  "--random", "20", "--seed", "5", "--timeout", "60", "--quiet"),
                              cwd=REPO, capture_output=True, text=True, timeout=120)
    assert dispatch.returncode == 0, dispatch.stdout + dispatch.stderr
    assert "tasks: 20 done" in dispatch.stdout and "timeline audit: OK" in dispatch.stdout
    watch = subprocess.run(cli("watch", "--fleet", FLEET, "--config", str(fleet.config("observers", "ops")), "--once"),
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert watch.returncode == 0 and "r19" in watch.stdout, watch.stderr
    stop_process(fleet.swarm)  # it writes what the robots did as it stops
    swarm_out = fleet.swarm.stdout.read() if fleet.swarm.stdout else ""
    assert f"{RUNNING}/{RUNNING} robots announced" in swarm_out, swarm_out
    audit = subprocess.run(cli("audit", str(fleet.record), "--map", str(MAP)), cwd=REPO, capture_output=True,
                           text=True, timeout=60)
    assert audit.returncode == 0, audit.stdout + audit.stderr
    run = json.loads(fleet.record.read_text())
    assert len(run["robots"]) == RUNNING
