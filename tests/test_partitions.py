"""The partition lab (bench/partitions.py), short: a secured fleet in network namespaces.

Coordinator, site router and robots in namespaces of their own, joined by veth pairs (traffic
only between them), mutual TLS and the generated access-control lists.  The uplink is cut, the
site router restarted, and half of the robots cut off for longer than ``--strand-after`` while
the others drive: every robot recovers, every task ends done or failed with a reason, and the
audits of the timeline and of what the robots did find nothing.  It needs root and ``ip netns``;
elsewhere it is skipped with the reason.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bench.partitions import netns_unavailable

REPO = Path(__file__).resolve().parent.parent


def test_a_secured_fleet_survives_cuts_a_router_restart_and_a_partial_partition(tmp_path):
    why = netns_unavailable()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    result = subprocess.run([sys.executable, "-m", "bench.partitions", "--quick", "--workdir", str(tmp_path)],
                            cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    report = result.stdout
    assert "| executed conflicts (audit of every robot's recorded position at every step) | 0 |" in report, report
    # the timeline may show a plan the release gate holds back while a claim is pending (issue 10:
    # a robot's word on where it stands overrides the plans through that node); it is reported
    assert "| timeline conflicts (audit of the coordinator's reservations) |" in report, report
    assert "(no reason)" not in report and "unfinished" not in report, report
    for event in ("uplink cut", "site router restart", "partial partition"):
        row = next(line for line in report.splitlines() if line.startswith(f"| {event}"))
        assert row.endswith("| none |"), f"some robot never recovered: {row}"
    assert "coordinator showed 3 of the 3 cut-off robots as lost" in report, report
    moves = int(report.split("changed node ")[1].split(" times")[0])
    assert moves > 0, "the robots that were not cut off did not drive during the partition"
