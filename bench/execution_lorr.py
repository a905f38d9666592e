"""``python -m chronofleet.bench.execution_lorr``: the live coordinator at the League of Robot Runners' scale.

Issue 12's done-when, measured from outside as ``chronofleet.bench.execution`` measures (its ``run_one``):
the coordinator daemon on LoRR's ``warehouse_large.map`` (38,586 free cells, ``maps/lorr/``) at
1 s steps, real ``chronofleet swarm`` processes whose robots stall as the LoRR problem's
``delayConfig`` says (``swarm --lorr-delays``), and in this process a task putter that keeps N
tasks open on random free cells (a new one whenever one ends).  N is below the number of
robots, so there are always free robots: *put -> planned* is then the coordinator's own latency,
not a queue waiting for a robot.

The coordinator is started first and the swarm once it answers (on this map it builds its search
space for a while), so *robots announced in* counts from the swarm's start.  The first burst of
tasks (every robot idle, N tasks at once) is planned before the measured window opens
(``warm-up``); the window is the steady state.  Per run the report gives everything
``chronofleet.bench.execution`` gives (executed conflicts: the independent audit of what the robots did;
the daemon's CPU share over the window; how long each kind of work held its event loop) plus
put -> planned for the tasks put in the window.

Two topologies (``--topology``): ``embedded``, the daemon is the Zenoh router its robots connect
to (what ``chronofleet coordinator`` does by default), and ``site-router``, a separate ``chronofleet
router`` process that daemon and swarm both connect to as clients, as a site that runs its own
router (zenohd, or ``chronofleet router``) would: the routing work for every key a robot declares
is then done in the router's process, whose CPU the report gives beside the daemon's.

Runs: ``L1K`` 1,000 robots (4 swarm processes), ``L5K`` 5,000 robots (8 processes); ``--runs``
picks, ``--robots`` and ``--open-tasks`` change them.  Results go to
``bench/results/execution-lorr.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from chronofleet.bench import MAPS_DIR, RESULTS_DIR
from chronofleet.bench.execution import SWARM_NICE_HELP, RunSpec, _f, render, run_one

LORR_MAP = MAPS_DIR / "lorr" / "maps" / "warehouse_large.map"
LORR_PROBLEM = MAPS_DIR / "lorr" / "warehouse_large_5000.json"


def plan_runs(args: argparse.Namespace) -> list[RunSpec]:
    specs = []
    for name, robots, processes, open_tasks in (("L1K", 1000, 4, 400), ("L5K", 5000, 8, 500)):
        if name not in args.runs:
            continue
        robots = args.robots or robots
        specs.append(RunSpec(name, robots, processes, args.steps, 1.0, 0.0, args.seed, LORR_MAP,
                             open_tasks=args.open_tasks or open_tasks,
                             swarm_args=("--lorr-delays", str(LORR_PROBLEM)),
                             delays=f"LoRR delays ({LORR_PROBLEM.name}: pDelay 0.001, 1..10 moves)",
                             warmup_s=args.warmup, topology=args.topology, swarm_nice=args.swarm_nice))
    return specs


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="L1K", help="comma-separated subset of L1K,L5K (default L1K)")
    p.add_argument("--robots", type=int, help="robots in the chosen run (default 1,000 / 5,000)")
    p.add_argument("--open-tasks", type=int, help="tasks kept open (default 400 / 500)")
    p.add_argument("--steps", type=int, default=120, help="coordinator steps of 1 s in the window (default 120)")
    p.add_argument("--warmup", type=float, default=240.0,
                   help="at most this long for the first burst of tasks to be planned before the window (default 240 s)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--topology", default="embedded", choices=["embedded", "site-router"],
                   help="embedded: the daemon is the Zenoh router (default); site-router: a separate "
                        "`chronofleet router` that the daemon and the swarm connect to, as a site running "
                        "zenohd would (the daemon's CPU then excludes routing; the router's is reported beside it)")
    p.add_argument("--planning-slice", type=float, metavar="MS", help="the daemon's --planning-slice (default: its own)")
    p.add_argument("--daemon-collector", choices=["python", "frozen", "settled"],
                   help="the daemon's --collector (default: its own, frozen)")
    p.add_argument("--daemon-log-level", default="warning", choices=["debug", "info", "warning", "error"])
    p.add_argument("--daemon-profile", action="store_true", help="cProfile of the daemon's loop in each run's folder")
    p.add_argument("--swarm-nice", type=int, default=0, metavar="N", help=SWARM_NICE_HELP)
    p.add_argument("--workdir", type=Path, help="keep logs, recordings and reports here (default: a temporary folder)")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "execution-lorr.md")
    p.add_argument("--json", type=Path, metavar="FILE", help="also dump every measured number as JSON")
    return p


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    args.runs = [n.strip() for n in args.runs.split(",") if n.strip()]
    unknown = sorted(set(args.runs) - {"L1K", "L5K"})
    if unknown:
        raise SystemExit(f"--runs: unknown run(s) {', '.join(unknown)} (choose from L1K, L5K)")
    began = time.monotonic()
    results = []
    with tempfile.TemporaryDirectory(prefix="chronofleet-lorr-") as tmp:
        workdir = args.workdir or Path(tmp)
        for spec in plan_runs(args):
            print(f"run {spec.describe()} ...", flush=True)
            extra = () if args.planning_slice is None else ("--planning-slice", str(args.planning_slice))
            if args.daemon_collector is not None:
                extra += ("--collector", args.daemon_collector)
            r = run_one(spec, workdir, args.daemon_log_level, profile=args.daemon_profile, daemon_args=extra)
            print(f"  done {r.done_in_window} tasks in {r.window_steps} steps, executed conflicts "
                  f"{_f(r.executed_conflicts)}, {r.wall_seconds:.0f} s" + (f"; error: {r.error}" if r.error else ""),
                  flush=True)
            results.append(r)
    args.quick = False
    text = render(results, args, time.monotonic() - began, title="The live coordinator on the League of Robot "
                  "Runners' large warehouse: announces, CPU, put -> planned, executed conflicts",
                  command="python -m chronofleet.bench.execution_lorr")
    print()
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps([{**r.__dict__, "spec": {**r.spec.__dict__, "map": str(r.spec.map)}}
                                         for r in results], default=str, indent=1))
    print(f"written to {args.out}")
    return 0 if all(r.executed_conflicts == 0 and not r.error for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
