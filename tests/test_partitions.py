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
    rows = {cells[1]: cells for cells in (line.strip("|").split(" | ") for line in report.splitlines()
                                          if line.startswith("| 1 | "))}
    for event in ("uplink cut", "site router restart", "partial partition"):
        row = next(cells for name, cells in rows.items() if name.startswith(event))
        assert row[-1].strip() == "none", f"some robot never recovered: {row}"
    partition = next(cells for name, cells in rows.items() if " of " in name and name[0].isdigit())
    assert not partition[1].startswith("0 of"), "the coordinator never noticed the partition"
    assert int(partition[2]) > 0, "the robots that were not cut off did not drive during the partition"
    safety = next(cells for name, cells in rows.items() if name.strip().isdigit())
    # executed conflicts must be 0; the timeline may show a plan the release gate holds back while a
    # claim is pending (a robot's word on where it stands overrides plans through that node)
    assert safety[1].strip() == "0", f"executed conflicts: {safety}"
    assert "done" in safety[3] and "unfinished" not in safety[3] and "(no reason)" not in safety[4], safety
