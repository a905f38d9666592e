"""The partition lab (bench/partitions.py), short: a secured fleet in network namespaces.

Coordinator, site router and robots in namespaces of their own, joined by veth pairs (traffic
only between them), mutual TLS and the generated access-control lists.  The uplink is cut, the
site router restarted, and half of the robots cut off for longer than ``--strand-after`` while
the others drive.  It must hold every time: no executed conflict (every robot's recorded
position at every step, audited), every robot reports again after each event, and the
coordinator notices the partition.  It needs root and ``ip netns``; elsewhere it is skipped.

Two things the lab shows are still open and make the test an expected failure when they
appear (bench/partitions.py, bench/results/partitions.md): the robots not cut off going ~10 s
without progress at the coordinator, and tasks still active 30 s after the last was put.  A
conflict in the coordinator's timeline is no longer among them: it was mended (a stranded
robot's drawing, tests/test_fleet.py), so a timeline conflict fails the test.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from chronofleet.bench.partitions import netns_unavailable

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent


def table_rows(report: str) -> dict[str, list[str]]:
    """The rows of run 1 in the report's tables, by their second cell."""
    rows = (line.strip().strip("|").split(" | ") for line in report.splitlines() if line.startswith("| 1 | "))
    return {cells[1].strip(): [c.strip() for c in cells] for cells in rows}


def test_a_secured_fleet_survives_cuts_a_router_restart_and_a_partial_partition(tmp_path):
    why = netns_unavailable()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    result = subprocess.run([sys.executable, "-m", "chronofleet.bench.partitions", "--quick", "--workdir", str(tmp_path)],
                            cwd=REPO, capture_output=True, text=True, timeout=300)
    report = result.stdout
    assert "## Safety and tasks" in report, result.stdout + result.stderr  # the lab ran to its report
    rows = table_rows(report)
    for event in ("uplink cut", "site router restart", "partial partition"):
        row = next(cells for name, cells in rows.items() if name.startswith(event))
        assert row[-1] == "none", f"some robot never recovered: {row}"
    partition = next(cells for name, cells in rows.items() if " of " in name and name[0].isdigit())
    assert not partition[1].startswith("0 of"), "the coordinator never noticed the partition"
    safety = next(cells for name, cells in rows.items() if name.isdigit())
    assert safety[1] == "0", f"executed conflicts: {report}"
    assert "(no reason)" not in safety[4] or "unfinished" in safety[3], f"a task ended without a reason: {safety}"
    open_issues = []
    if float(partition[3].removesuffix(" s")) > 2.0:
        open_issues.append(f"the robots not cut off went {partition[3]} without progress at the coordinator")
    assert safety[2] == "0", "timeline conflicts: " + next(
        (line for line in report.splitlines() if line.startswith("Timeline findings")), "")
    if "unfinished" in safety[3]:
        open_issues.append(f"tasks: {safety[3]}")
    if open_issues:
        pytest.xfail("known open partition issues: " + "; ".join(open_issues))
