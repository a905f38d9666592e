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

Each process started is a :class:`FleetProcess`: what a test or a benchmark does to a process
is said there once -- wait for an event in its log, kill it and start the same command again,
pause and resume it (SIGSTOP / SIGCONT, its whole process group if it has one), notice that it
ended by itself, stop it with a given signal and get its exit status::

    daemon = fleet.start_coordinator("--data", str(data))
    daemon.wait_event("serving")
    daemon.kill()                         # SIGKILL: a crash
    daemon.start()                        # the same command again, into coordinator-1.log
    restored = daemon.wait_event("restored")
    assert daemon.stop(sig=signal.SIGINT) == 0

Choices, and why:

* **Real processes, started as a user starts them** (``python -m chronofleet.coordinator.cli ...``), so what
  is tested and measured is the command line, not a Python shortcut.  They run in the caller's
  working folder (relative paths mean what the caller meant) with this interpreter, hence the
  ``chronofleet`` installed in it (``make`` installs the checkout in ``.venv``, editable).
* **Every process writes its stdout and stderr to a file in** ``folder`` (``coordinator.log``,
  ``swarm-0.log``, ...), never to a pipe: a pipe nobody reads fills up and stalls a chatty
  process.  :meth:`FleetProcess.output` reads one back, and :meth:`FleetProcess.wait_event` waits
  for a JSON event in it (every command logs JSON lines when its stderr is not a terminal, as
  here; ``--log-format json`` says so explicitly).  A restarted process writes a new file, so
  that each start's events are its own.
* **Ready means answering**: :meth:`LocalFleet.wait_ready` waits until the coordinator answers its
  status query (a session opens as soon as the router listens, while the daemon may still be
  loading its map), and fails at once, with the log's tail, if the process has exited.
* **Stopping is SIGTERM, then a bounded wait, then SIGKILL** (:meth:`FleetProcess.stop`,
  :func:`stop_process`): every command shuts down cleanly on SIGTERM, and nothing outlives a test
  that failed half-way.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TypeVar

import msgpack
import zenoh

from chronofleet.connection import session_config
from chronofleet.files.logs import parse_event_line
from chronofleet.shared.protocol import Keys

T = TypeVar("T")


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


def stop_process(proc: subprocess.Popen | FleetProcess | None, timeout: float = 15.0) -> int | None:
    """SIGTERM, wait up to ``timeout`` s, then SIGKILL; the exit status (None: never started)."""
    if proc is None:
        return None
    if isinstance(proc, FleetProcess):
        return proc.stop(timeout)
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


@dataclass
class Incarnation:
    """One start of a :class:`FleetProcess`: when, its log file (a name in the fleet's folder), how it ended."""

    number: int
    started_at: float            # time.time()
    log: str
    ended_at: float | None = None
    ended_by: str = ""           # "killed", "stopped", "exited" (by itself), or how a stop went
    exit_code: int | None = None


class FleetProcess:
    """One ``chronofleet`` command of a local fleet, started again with the same argv after it ended.

    What a test or a benchmark does to a process, said once: start it (:meth:`start`, also after
    a kill: the same command, a new :class:`Incarnation` and a log file of its own), crash it
    (:meth:`kill`: SIGKILL), hang it (:meth:`pause` / :meth:`resume`: SIGSTOP / SIGCONT), stop
    it (:meth:`stop`: SIGTERM, or another signal, then SIGKILL if it does not end), notice that
    it ended by itself (:meth:`noticed_exit`), and read what it logged (:meth:`output`, and the
    JSON events of :mod:`chronofleet.files.logs` with :meth:`events`, :meth:`find_event` and
    :meth:`wait_event`; off a terminal every command logs JSON by default).

    Started with ``start_new_session=True`` it is the leader of a process group of its own, and
    kill, pause and the SIGKILL of a stop that timed out reach the whole group: a swarm is a
    parent and its workers, and killing the parent alone lets the workers notice and close
    cleanly (no crash at all), pausing it alone stops nothing that drives.  A stop's first
    signal goes to the process alone, which then ends its children in order.

    The methods of :class:`subprocess.Popen` that callers use (``pid``, ``returncode``,
    :meth:`poll`, :meth:`wait`, :meth:`send_signal`) speak of the current incarnation.
    """

    def __init__(self, name: str, argv: list[str], folder: Path, log: str, env: dict[str, str], **popen: Any):
        self.name = name
        self.argv = argv
        self.folder = folder
        self.log_pattern = log
        self.env = env
        self.popen = popen
        self.own_group = bool(popen.get("start_new_session"))
        self.proc: subprocess.Popen | None = None
        self.incarnations: list[Incarnation] = []
        self.paused = False
        self._events: list[dict[str, Any]] = []
        self._read_to = 0  # bytes of the current log read into _events (whole lines only)

    def log_name(self, number: int) -> str:
        """The log file of incarnation ``number``: ``log`` with ``{n}`` filled in (``swarm-a-{n:02d}.log``),
        or, for a name without ``{n}``, the name itself first and ``<stem>-<n><suffix>`` after restarts."""
        if "{n" in self.log_pattern:
            return self.log_pattern.format(n=number)
        if number == 0:
            return self.log_pattern
        path = Path(self.log_pattern)
        return f"{path.stem}-{number}{path.suffix}"

    # -- its life ---------------------------------------------------------------------------
    def start(self) -> FleetProcess:
        """Start (or start again) the command, its output to a new log file; not yet ready."""
        if self.alive():
            raise FleetProcessError(f"{self.name} is already running (pid {self._proc().pid})")
        number = len(self.incarnations)
        log = self.log_name(number)
        with (self.folder / log).open("w") as out:  # the child keeps its own copy of the descriptor
            self.proc = subprocess.Popen(self.argv, env=self.env, stdin=subprocess.DEVNULL, stdout=out,
                                         stderr=subprocess.STDOUT, **self.popen)
        self.incarnations.append(Incarnation(number, time.time(), log))
        self.paused = False
        self._events, self._read_to = [], 0
        return self

    @property
    def incarnation(self) -> Incarnation:
        """The current (latest) start."""
        if not self.incarnations:
            raise FleetProcessError(f"{self.name} was never started")
        return self.incarnations[-1]

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> int:
        """SIGKILL (to its process group if it has one), as a crash; waits for it; its exit status."""
        proc = self._proc()
        how = "killed" if proc.poll() is None else "exited"
        self._signal(signal.SIGKILL)
        proc.wait()
        self.paused = False
        self._ended(how)
        return proc.returncode

    def pause(self) -> None:
        """SIGSTOP (to its process group if it has one): a hung host, whose sessions stay open."""
        self._signal(signal.SIGSTOP)
        self.paused = True

    def resume(self) -> None:
        """SIGCONT after :meth:`pause`."""
        self._signal(signal.SIGCONT)
        self.paused = False

    def stop(self, timeout: float = 15.0, sig: int = signal.SIGTERM) -> int | None:
        """Send ``sig`` (SIGTERM: a clean shutdown) to the process, wait up to ``timeout`` s, then
        SIGKILL (its group if it has one); its exit status (None: never started).  A paused process
        is resumed first, so that it can act on ``sig``; one that already ended is left as it was."""
        if self.proc is None:
            return None
        if self.incarnation.ended_at is not None:
            return self.proc.returncode
        if self.proc.poll() is not None:
            self._ended("exited")
            return self.proc.returncode
        if self.paused:
            self.resume()
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout)
            how = "stopped"
        except subprocess.TimeoutExpired:
            self._signal(signal.SIGKILL)
            self.proc.wait()
            how = f"stopped (SIGKILL after {signal.Signals(sig).name} timed out)"
        self._ended(how)
        return self.proc.returncode

    def noticed_exit(self) -> bool:
        """True, once, when the current incarnation has ended by itself (not killed or stopped)."""
        if self.proc is not None and self.proc.poll() is not None and self.incarnation.ended_at is None:
            self._ended("exited")
            return True
        return False

    def _proc(self) -> subprocess.Popen:
        if self.proc is None:
            raise FleetProcessError(f"{self.name} was never started")
        return self.proc

    def _signal(self, sig: int) -> None:
        proc = self._proc()
        if not self.own_group:
            proc.send_signal(sig)  # nothing once it has been waited for
            return
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:  # the whole group has ended
            pass

    def _ended(self, how: str) -> None:
        current = self.incarnation
        if current.ended_at is None:
            current.ended_at, current.ended_by = time.time(), how
            current.exit_code = self._proc().returncode

    # -- what subprocess.Popen's callers use ------------------------------------------------
    @property
    def pid(self) -> int:
        return self._proc().pid

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    def poll(self) -> int | None:
        return self._proc().poll()

    def wait(self, timeout: float | None = None) -> int:
        return self._proc().wait(timeout=timeout)

    def send_signal(self, sig: int) -> None:
        """``sig`` to the process alone (see :meth:`kill` and :meth:`pause` for its group)."""
        self._proc().send_signal(sig)

    # -- what it logged ---------------------------------------------------------------------
    @property
    def log_path(self) -> Path:
        """The current incarnation's log file."""
        return self.folder / self.incarnation.log

    def output(self) -> str:
        """Everything the current incarnation wrote so far (stdout and stderr)."""
        return self.log_path.read_text(errors="replace")

    def log_tail(self, chars: int = 2000) -> str:
        """``; its log (PATH) ends:`` and the last ``chars`` characters, for an error message."""
        return f"; its log ({self.log_path}) ends:\n{self.output()[-chars:]}"

    def events(self) -> list[dict[str, Any]]:
        """The current incarnation's log lines so far, each as its JSON event
        (:func:`chronofleet.files.logs.parse_event_line`: a line that is not JSON is ``unstructured``).

        The file is read on from where the last call stopped, whole lines only: a line the process
        is still writing is read next time."""
        with self.log_path.open("rb") as f:
            f.seek(self._read_to)
            chunk = f.read()
        complete = chunk[:chunk.rfind(b"\n") + 1]
        self._read_to += len(complete)
        self._events += [parse_event_line(line) for line in complete.decode(errors="replace").splitlines()]
        return self._events

    def find_event(self, event: str, **fields: Any) -> dict[str, Any] | None:
        """The first logged ``event`` whose fields include ``fields`` (a field given as None: logged as null, or not logged)."""
        for record in self.events():
            if record.get("event") == event and all(record.get(k) == v for k, v in fields.items()):
                return record
        return None

    def wait_event(self, event: str, timeout: float = 20.0, **fields: Any) -> dict[str, Any]:
        """Wait until :meth:`find_event` finds ``event``; fails at once, with the log's tail, if the
        process ends before it logged it, and after ``timeout`` s otherwise."""
        return self._wait_for(lambda: self.find_event(event, **fields), f"{event} {fields}", timeout)

    def wait_line(self, text: str, timeout: float = 20.0) -> str:
        """The first line of its output that holds ``text``, once there is one (a log in text
        format, a command's own words); fails as :meth:`wait_event` does."""
        def found() -> str | None:
            return next((line for line in self.output().splitlines() if text in line), None)
        return self._wait_for(found, f"a line with {text!r}", timeout)

    def _wait_for(self, found: Callable[[], T | None], what: str, timeout: float) -> T:
        deadline = time.monotonic() + timeout
        while True:
            ended = self._proc().poll() is not None  # looked at before the last read of the log
            value = found()
            if value is not None:
                return value
            if ended:
                raise FleetProcessError(f"{self.name} exited with status {self._proc().returncode} before it "
                                        f"logged {what}" + self.log_tail())
            if time.monotonic() > deadline:
                raise FleetProcessError(f"{self.name} logged no {what} within {timeout} s" + self.log_tail())
            time.sleep(0.01)


class LocalFleet:
    """One coordinator and any number of swarms on ``endpoint``, their logs in ``folder``.

    ``map_path``, ``fleet`` and ``step_seconds`` are given to every process started; the other
    options of each command go to :meth:`start_coordinator` and :meth:`start_swarm`, which
    return the :class:`FleetProcess` they started.
    """

    def __init__(self, map_path: str | Path, folder: str | Path, *, fleet: str = "default",
                 step_seconds: float = 0.1, endpoint: str | None = None):
        self.map = str(map_path)
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.keys = Keys(fleet)
        self.step_seconds = step_seconds
        self.endpoint = endpoint or free_endpoint()
        self.coordinator: FleetProcess | None = None
        self.swarms: list[FleetProcess] = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")

    # -- starting ---------------------------------------------------------------------------
    def coordinator_command(self, *extra: str, listen: bool = True) -> list[str]:
        where = ["--listen", self.endpoint] if listen else []
        return chronofleet_command("coordinator", "--map", self.map, *where, "--fleet", self.keys.fleet,
                                   "--step-seconds", str(self.step_seconds), *extra)

    def swarm_command(self, count: int, *extra: str) -> list[str]:
        return chronofleet_command("swarm", "--count", str(count), "--map", self.map, "--connect", self.endpoint,
                                   "--fleet", self.keys.fleet, *extra)

    def start_coordinator(self, *extra: str, log: str = "coordinator.log", listen: bool = True,
                          **popen: Any) -> FleetProcess:
        """Start the coordinator with the extra options; not yet ready (:meth:`session` waits).

        It is the router on ``endpoint``; with ``listen=False`` it gets no ``--listen``, for a
        coordinator that joins a router of the caller's on ``endpoint`` (``--connect``) or whose
        ``--config`` file says where it listens.  A coordinator killed on purpose is started again
        with its own :meth:`FleetProcess.start`; this starts a new command, once the last one ended.
        ``popen``: more :class:`subprocess.Popen` arguments, as for :meth:`start_swarm`.
        """
        if self.coordinator is not None and self.coordinator.alive():
            raise FleetProcessError("a coordinator of this fleet is already running")
        self.coordinator = self._start("coordinator", self.coordinator_command(*extra, listen=listen), log, **popen)
        return self.coordinator

    def start_swarm(self, count: int, *extra: str, log: str | None = None, **popen: Any) -> FleetProcess:
        """Start ``chronofleet swarm`` with ``count`` robots (ids from 0) and the extra options.

        ``popen``: more :class:`subprocess.Popen` arguments, e.g. ``start_new_session=True`` for
        a swarm that is killed or paused with its whole process group (:class:`FleetProcess`).
        """
        name = f"swarm-{len(self.swarms)}"
        swarm = self._start(name, self.swarm_command(count, *extra), log or f"{name}.log", **popen)
        self.swarms.append(swarm)
        return swarm

    def _start(self, name: str, argv: list[str], log: str, **popen: Any) -> FleetProcess:
        return FleetProcess(name, argv, self.folder, log, self.env, **popen).start()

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
                                            + (self.coordinator.log_tail() if self.coordinator else "")) from None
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
                                        + (self.coordinator.log_tail() if self.coordinator else ""))
            time.sleep(0.1)

    def _check_coordinator_runs(self) -> None:
        if self.coordinator is not None and self.coordinator.poll() is not None:
            raise FleetProcessError(f"the coordinator exited with status {self.coordinator.returncode}"
                                    + self.coordinator.log_tail())

    def log(self, proc: FleetProcess) -> str:
        """Everything ``proc`` wrote so far (:meth:`FleetProcess.output`)."""
        return proc.output()

    # -- stopping ---------------------------------------------------------------------------
    def stop_swarms(self, timeout: float = 30.0) -> list[int | None]:
        """Stop every swarm (each writes its recording and report as it stops); their exit statuses."""
        return [swarm.stop(timeout) for swarm in self.swarms]

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the swarms, then the coordinator (robots first, so none waits on a missing one)."""
        try:
            self.stop_swarms(timeout)
        finally:
            if self.coordinator is not None:
                self.coordinator.stop(timeout)

    def __enter__(self) -> LocalFleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
