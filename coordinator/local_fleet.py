"""A whole fleet on this machine: a coordinator and swarms as real processes on a free loopback port.

``chronofleet demo``, the end-to-end benchmarks and the end-to-end tests all need the same thing:
start ``chronofleet coordinator`` listening on a port nobody uses, start one or more ``chronofleet
swarm`` processes connected to it, wait until the coordinator answers, do something, and stop
everything again however it went.  :class:`LocalFleet` is that, once::

    with LocalFleet(map_path, folder=tmp_path, step_seconds=0.1) as fleet:
        fleet.start_coordinator("--log-level", "warning")
        fleet.start_swarm(6, "--record", str(tmp_path / "run.json"))
        with fleet.session() as session:
            ...
    # the swarms are stopped first (on SIGTERM a swarm writes its recording), then the coordinator

Choices, and why:

* **Real processes, started as a user starts them** (``python -m chronofleet.coordinator.cli ...``), so what
  is tested and measured is the command line, not a Python shortcut.  They run in the caller's
  working folder (relative paths mean what the caller meant) with this interpreter, hence the
  ``chronofleet`` installed in it (``make`` installs the checkout in ``.venv``, editable).
* **Every process writes its stdout and stderr to a file in** ``folder`` (``coordinator.log``,
  ``swarm-0.log``, ...), never to a pipe: a pipe nobody reads fills up and stalls a chatty
  process.  :meth:`LocalFleet.log` reads one back.
* **Ready means answering**: :meth:`LocalFleet.wait_ready` waits until the coordinator answers its
  status query (a session opens as soon as the router listens, while the daemon may still be
  loading its map), and fails at once, with the log's tail, if the process has exited.
* **Stopping is SIGTERM, then a bounded wait, then SIGKILL** (:func:`stop_process`): every command
  shuts down cleanly on SIGTERM, and nothing outlives a test that failed half-way.

The free port is found by binding port 0 and closing the socket again; another process could in
principle take it before the coordinator does, which on loopback in practice does not happen.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from chronofleet.connection import session_config
from chronofleet.shared.protocol import Keys


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """A Zenoh endpoint on a free loopback port, e.g. ``tcp/127.0.0.1:40417``."""
    return f"tcp/127.0.0.1:{free_port()}"


def chronofleet_command(*args: str) -> list[str]:
    """The argv that runs ``chronofleet ARGS`` with this interpreter and this checkout."""
    return [sys.executable, "-m", "chronofleet.coordinator.cli", *args]


def open_when_ready(endpoint: str, timeout: float) -> zenoh.Session:
    """A client session to ``endpoint``, once something (a daemon still importing) listens there."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(session_config(mode="client", connect=[endpoint]))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def stop_process(proc: subprocess.Popen | None, timeout: float = 15.0) -> int | None:
    """SIGTERM, wait up to ``timeout`` s, then SIGKILL; the exit status (None: never started)."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class FleetProcessError(RuntimeError):
    """A process of the local fleet exited or did not become ready; the message ends with its log."""


class LocalFleet:
    """One coordinator and any number of swarms on ``endpoint``, their logs in ``folder``.

    ``map_path``, ``fleet`` and ``step_seconds`` are given to every process started; the other
    options of each command go to :meth:`start_coordinator` and :meth:`start_swarm`.
    """

    def __init__(self, map_path: str | Path, folder: str | Path, *, fleet: str = "default",
                 step_seconds: float = 0.1, endpoint: str | None = None):
        self.map = str(map_path)
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.keys = Keys(fleet)
        self.step_seconds = step_seconds
        self.endpoint = endpoint or free_endpoint()
        self.coordinator: subprocess.Popen | None = None
        self.swarms: list[subprocess.Popen] = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._logs: dict[int, Path] = {}

    # -- starting ---------------------------------------------------------------------------
    def coordinator_command(self, *extra: str) -> list[str]:
        return chronofleet_command("coordinator", "--map", self.map, "--listen", self.endpoint,
                                   "--fleet", self.keys.fleet, "--step-seconds", str(self.step_seconds), *extra)

    def swarm_command(self, count: int, *extra: str) -> list[str]:
        return chronofleet_command("swarm", "--count", str(count), "--map", self.map, "--connect", self.endpoint,
                                   "--fleet", self.keys.fleet, *extra)

    def start_coordinator(self, *extra: str, log: str = "coordinator.log") -> subprocess.Popen:
        """Start the coordinator (router on ``endpoint``) with the extra options; not yet ready."""
        if self.coordinator is not None and self.coordinator.poll() is None:
            raise FleetProcessError("a coordinator of this fleet is already running")
        self.coordinator = self._start(self.coordinator_command(*extra), log)
        return self.coordinator

    def start_swarm(self, count: int, *extra: str, log: str | None = None, **popen: Any) -> subprocess.Popen:
        """Start ``chronofleet swarm`` with ``count`` robots (ids from 0) and the extra options.

        ``popen``: more :class:`subprocess.Popen` arguments, e.g. ``start_new_session=True`` for
        a swarm that a test kills with its whole process group.
        """
        swarm = self._start(self.swarm_command(count, *extra), log or f"swarm-{len(self.swarms)}.log", **popen)
        self.swarms.append(swarm)
        return swarm

    def _start(self, argv: list[str], log: str, **popen: Any) -> subprocess.Popen:
        path = self.folder / log
        with path.open("w") as out:  # the child keeps its own copy of the descriptor
            proc = subprocess.Popen(argv, env=self.env, stdin=subprocess.DEVNULL, stdout=out,
                                    stderr=subprocess.STDOUT, **popen)
        self._logs[proc.pid] = path
        return proc

    # -- talking to it ----------------------------------------------------------------------
    def session(self, timeout: float = 20.0) -> zenoh.Session:
        """A client session to the coordinator once it answers (see :meth:`wait_ready`)."""
        deadline = time.monotonic() + timeout
        while True:
            self._check_coordinator_runs()
            try:
                session = zenoh.open(session_config(mode="client", connect=[self.endpoint]))
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise FleetProcessError(f"nothing listens on {self.endpoint} after {timeout} s"
                                            + (self._tail(self.coordinator) if self.coordinator else "")) from None
                time.sleep(0.2)
        try:
            self.wait_ready(session, max(1.0, deadline - time.monotonic()))
        except BaseException:
            session.close()
            raise
        return session

    def wait_ready(self, session: zenoh.Session, timeout: float = 20.0) -> dict[str, Any]:
        """Wait until the coordinator answers its status query; returns the status."""
        deadline = time.monotonic() + timeout
        while True:
            self._check_coordinator_runs()
            for reply in session.get(self.keys.status, timeout=min(1.0, timeout)):
                if reply.ok is not None:
                    return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
            if time.monotonic() > deadline:
                raise FleetProcessError(f"the coordinator on {self.endpoint} did not answer within {timeout} s"
                                        + (self._tail(self.coordinator) if self.coordinator else ""))
            time.sleep(0.1)

    def _check_coordinator_runs(self) -> None:
        if self.coordinator is not None and self.coordinator.poll() is not None:
            raise FleetProcessError(f"the coordinator exited with status {self.coordinator.returncode}"
                                    + self._tail(self.coordinator))

    def log(self, proc: subprocess.Popen) -> str:
        """Everything ``proc`` wrote so far."""
        return self._logs[proc.pid].read_text(errors="replace")

    def _tail(self, proc: subprocess.Popen, chars: int = 2000) -> str:
        return f"; its log ({self._logs[proc.pid]}) ends:\n{self.log(proc)[-chars:]}"

    # -- stopping ---------------------------------------------------------------------------
    def stop_swarms(self, timeout: float = 30.0) -> list[int | None]:
        """Stop every swarm (each writes its recording and report as it stops); their exit statuses."""
        return [stop_process(swarm, timeout) for swarm in self.swarms]

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the swarms, then the coordinator (robots first, so none waits on a missing one)."""
        try:
            self.stop_swarms(timeout)
        finally:
            stop_process(self.coordinator, timeout)

    def __enter__(self) -> LocalFleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
