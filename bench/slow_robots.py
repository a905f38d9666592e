"""``python -m chronofleet.bench.slow_robots``: does the delay bound keep one slow robot from holding up the fleet?

Issue 5 asks that a robot running late past a bound be re-planned, "so that one slow robot does not
hold up the fleet for long".  This measures exactly that, on the pure coordinator logic
and the robots' own plan follower (:mod:`chronofleet.bench.fleet_sim`, the loop the fleet tests run), where
hundreds of runs take minutes and the only difference between two runs is the setting under test:

* warehouse-small, 30 robots, a saturated lifelong queue (3 random goals submitted per step),
  300 steps, every robot stalling on 5 % of its moves;
* scenarios: nobody slow; one robot stalling on 50 % of its moves; one on 85 % (about seven steps
  per move); three robots on 70-80 %;
* each scenario with the delay bound off (``replan_delay_steps=0``) and on (8 steps, the daemon's
  default), on the same seeds: same starts, same goals, same stalls as far as the runs agree.

Per run: tasks done, steps the *other* robots stood blocked (due to move but not released), the
re-timings, and the audit of the executed trajectories (must be 0 conflicts).  The report gives
medians over seeds, the median of the per-seed ratio on/off and on how many seeds "on" did better.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_markdown, markdown_table
from chronofleet.bench.fleet_sim import simulate
from chronofleet.files.maps import load_map
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.fleet import Fleet

SCENARIOS: dict[str, dict[str, float]] = {
    "nobody slow": {},
    "one robot, 50 % stalls": {"r1": 0.5},
    "one robot, 85 % stalls": {"r1": 0.85},
    "three robots, 70-80 % stalls": {"r1": 0.8, "r2": 0.75, "r3": 0.7},
}
BOUND = 8


@dataclass(frozen=True)
class Outcome:
    done: int
    blocked_others: int
    retimed: int
    conflicts: int


def run_once(graph, slow: dict[str, float], bound: int, seed: int, robots: int, steps: int) -> Outcome:
    fleet = Fleet(graph, strand_after_steps=10 ** 6, replan_delay_steps=bound)
    run = simulate(fleet, robots=robots, steps=steps, seed=seed, delay_prob=0.05, slow=slow, tasks_per_step=3)
    report = audit_plan(graph, run.trajectories())
    return Outcome(run.tasks_done, sum(n for r, n in run.blocked.items() if r not in slow),
                   fleet.counters.retimed, len(report.findings))


def render(rows: list[list[str]], args: argparse.Namespace, seconds: float) -> str:
    headers = ["Scenario", "Tasks done, bound off (median)", f"Tasks done, bound {BOUND} (median)",
               "Ratio on/off (median of seeds)", "Seeds better with the bound", "Others' blocked steps off -> on",
               "Re-timings (median)", "Executed conflicts"]
    return "\n\n".join([
        "# One slow robot and the delay bound (bench/slow_robots.py)",
        f"`python -m chronofleet.bench.slow_robots --seeds {args.seeds} --robots {args.robots} --steps {args.steps}` "
        f"on {args.map}, took {seconds:.0f} s.",
        "## Machine", machine_markdown(),
        "## Results", markdown_table(headers, rows),
        "Tasks done are over the whole fleet in the window, slow robots included; *blocked* counts the "
        "steps the other robots had a move due but were not released, summed over them (median over "
        "seeds). The robots are robot_client's PlanFollower on a SimulatedDriver each (bench/fleet_sim.py): "
        "a release reaches a robot half a step after it is made, as in the live system. The bound only "
        "acts on a robot whose own measured pace is slow (it takes under 70 % of its chances to move), so "
        "a fleet that keeps up is left as it is unless a robot's ordinary stalls happen to bunch up "
        "(*seeds better* in the first row counts the runs where that happened).",
    ]) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m chronofleet.bench.slow_robots", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--robots", type=int, default=30)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--map", default="warehouse-small")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "slow_robots.md")
    args = parser.parse_args(argv)
    graph = load_map(MAPS_DIR / f"{args.map}.yaml")
    began = time.perf_counter()
    rows = []
    for name, slow in SCENARIOS.items():
        off = [run_once(graph, slow, 0, s, args.robots, args.steps) for s in range(args.seeds)]
        on = [run_once(graph, slow, BOUND, s, args.robots, args.steps) for s in range(args.seeds)]
        ratios = [b.done / a.done for a, b in zip(off, on) if a.done]
        rows.append([
            name,
            f"{statistics.median(o.done for o in off):g}",
            f"{statistics.median(o.done for o in on):g}",
            f"{statistics.median(ratios):.3f}" if ratios else "-",
            f"{sum(b.done > a.done for a, b in zip(off, on))} of {args.seeds} "
            f"(worse on {sum(b.done < a.done for a, b in zip(off, on))})",
            f"{statistics.median(o.blocked_others for o in off):g} -> {statistics.median(o.blocked_others for o in on):g}",
            f"{statistics.median(o.retimed for o in on):g}",
            str(sum(o.conflicts for o in off + on)),
        ])
        print(" | ".join(rows[-1]), flush=True)
    report = render(rows, args, time.perf_counter() - began)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report)
    print(report)
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
