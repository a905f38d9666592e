"""``python -m chronofleet.bench.zenoh_router_load``: how long a bare Zenoh router takes to take in a
fleet's declarations and first announces, with no coordinator logic at all.

Why: with 5,000 robots the daemon's embedded router took minutes to let every robot in
(bench/results/execution-lorr-5000.md), and stack samples of its threads showed them in Zenoh's
routing (``Resource::get_matches`` under the routing tables' lock), not in Python.  This
separates Zenoh's part: a router (a Python session in router mode, as the daemon's) with the
daemon's wildcard declarations (liveliness subscriber on ``robots/*/alive``, subscriber on
``robots/*/progress``, queryable on ``robots/*/announce`` answered from one thread), and
``--processes`` client sessions that declare, per robot, what ``robot_client`` declares (a
liveliness token, a querier for the announce, a progress publisher, and the plan and release
subscribers) and ask the announce once.  ``--layout per-process`` declares the plan and release
subscribers once per session on ``robots/*/...`` instead of once per robot, to show what the
per-robot subscribers cost, and ``--publishers none`` leaves out the progress publishers, to
show what their declarations cost.
``--coordinator client`` puts the daemon's declarations on a client
session of a separate router (a site router, ``chronofleet router``) instead of on the router's
own session, as ``chronofleet.bench.execution_lorr --topology site-router`` runs the daemon.  The
figure is the time from the start until every robot's announce is answered, per run; on a shared
machine it varies by a factor of two between runs.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time

import zenoh

from chronofleet.connection import session_config
from chronofleet.coordinator.local_fleet import free_port


def _client(endpoint: str, index: int, robots: int, layout: str, out, go, publishers: str = "declared") -> None:
    session = zenoh.open(session_config(mode="client", connect=[endpoint]))
    kept: list[object] = []
    go.wait()
    began = time.monotonic()
    if layout == "per-process":
        kept += [session.declare_subscriber("f/robots/*/plan", zenoh.handlers.RingChannel(64)),
                 session.declare_subscriber("f/robots/*/release", zenoh.handlers.RingChannel(64))]
    answers = []
    for i in range(robots):
        key = f"f/robots/r{index}_{i}"
        if layout == "per-robot":
            kept += [session.declare_subscriber(key + "/plan", zenoh.handlers.RingChannel(8)),
                     session.declare_subscriber(key + "/release", zenoh.handlers.RingChannel(4))]
        kept.append(session.liveliness().declare_token(key + "/alive"))
        querier = session.declare_querier(key + "/announce", timeout=120.0)
        kept.append(querier)
        answers.append(querier.get(payload=b"hello"))
        if publishers == "declared":
            kept.append(session.declare_publisher(key + "/progress"))
    answered = sum(1 for replies in answers for reply in replies if reply.ok is not None)
    out.put((answered, time.monotonic() - began))
    time.sleep(0.5)
    session.close()


def run(robots: int, processes: int, layout: str, coordinator: str = "router",
        publishers: str = "declared") -> tuple[int, float]:
    """(robots answered, seconds until the last was) for one fleet on a fresh router."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(session_config(mode="router", listen=[endpoint]))
    daemon = router if coordinator == "router" else zenoh.open(session_config(mode="client", connect=[endpoint]))
    try:
        kept = [daemon.liveliness().declare_subscriber("f/robots/*/alive", zenoh.handlers.FifoChannel(1 << 16)),
                daemon.declare_subscriber("f/robots/*/progress", zenoh.handlers.FifoChannel(1 << 16))]
        announces = daemon.declare_queryable("f/robots/*/announce", zenoh.handlers.FifoChannel(1 << 16))
        stop = threading.Event()

        def answer() -> None:
            while not stop.is_set():
                query = announces.try_recv()
                if query is None:
                    time.sleep(0.001)
                    continue
                with query:
                    query.reply(str(query.key_expr), b"ok")

        answering = threading.Thread(target=answer, daemon=True)
        answering.start()
        ctx = mp.get_context("spawn")
        out, go = ctx.Queue(), ctx.Event()
        per = robots // processes
        workers = [ctx.Process(target=_client, args=(endpoint, w, per, layout, out, go, publishers)) for w in range(processes)]
        for w in workers:
            w.start()
        time.sleep(3.0)  # every session open before the clock starts
        go.set()
        results = [out.get(timeout=600) for _ in workers]
        for w in workers:
            w.join(timeout=30)
        stop.set()
        answering.join(timeout=5)
        del kept
        return sum(r[0] for r in results), max(r[1] for r in results)
    finally:
        if daemon is not router:
            daemon.close()
        router.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", default="1000,2000", help="comma-separated fleet sizes (default 1000,2000)")
    p.add_argument("--processes", type=int, default=8, help="client sessions (default 8, as the 5,000-robot run)")
    p.add_argument("--layout", default="per-robot,per-process",
                   help="per-robot (as robot_client), per-process (plan and release subscribers per session)")
    p.add_argument("--coordinator", default="router", choices=["router", "client"],
                   help="router: the daemon's declarations on the router's own session (the embedded router, "
                        "default); client: on a client session of the router (a site router in front of it)")
    p.add_argument("--publishers", default="declared", choices=["declared", "none"],
                   help="declared: a progress publisher per robot, as robot_client (default); none: without them")
    args = p.parse_args(argv)
    print(f"load average {' / '.join(open('/proc/loadavg').read().split()[:3])}; {os.cpu_count()} cores", flush=True)
    for robots in [int(n) for n in args.robots.split(",")]:
        for layout in args.layout.split(","):
            answered, seconds = run(robots, args.processes, layout, args.coordinator, args.publishers)
            print(f"{robots} robots, {layout} subscribers, {args.publishers} publishers, "
                  f"coordinator on the {args.coordinator}'s session: "
                  f"{answered} answered, the last after {seconds:.2f} s",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
