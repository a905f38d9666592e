"""``python -m chronofleet.bench.peers``: runs without the peers, audits every plan, reads the peers' output."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

from chronofleet.bench import peers
from chronofleet.bench.movingai import scen_problem
from chronofleet.files.maps import load_map
from chronofleet.shared.costs import CostModel

REPO = Path(__file__).resolve().parent.parent
MAPS = REPO / "maps"


@pytest.mark.slow
def test_without_the_peers_chronofleet_runs_alone_and_says_so(tmp_path):
    """A user's checkout: no ../shared; the maps/ copies serve, the peers are skipped with a note."""
    empty = tmp_path / "shared"
    empty.mkdir()
    out = tmp_path / "results"
    done = subprocess.run([sys.executable, "-m", "chronofleet.bench.peers", "--maps", "room-32-32-4", "--agents", "10,20",
                           "--scens", "1,2", "--shared", str(empty), "--out", str(out), "--time-limit", "10"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader((out / "peers.csv").open()))
    assert {r["planner"] for r in rows} == {"reservation-dijkstra", "lacam"}
    assert len(rows) == 2 * 2 * 2 and all(r["solved"] == "True" and r["findings"] == "0" for r in rows)
    report = (out / "peers.md").read_text()
    assert "LaCAM3 skipped: no ../shared/peers/build-lacam3.sh" in report
    assert "pypibt skipped" in report
    assert "| room-32-32-4 | 20 | lacam | 2/2 |" in report
    # a second run resumes: nothing is planned again
    again = subprocess.run([sys.executable, "-m", "chronofleet.bench.peers", "--maps", "room-32-32-4", "--agents", "10,20",
                            "--scens", "1,2", "--shared", str(empty), "--out", str(out), "--time-limit", "10"],
                           cwd=REPO, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "solved in" not in again.stdout
    assert len(list(csv.DictReader((out / "peers.csv").open()))) == len(rows)


def instance(k: int):
    graph = load_map(MAPS / "room-32-32-4.map")
    inst = peers.Instance("room-32-32-4", MAPS / "room-32-32-4.map", MAPS / "room-32-32-4-random-1.scen", 1, k)
    return graph, inst, scen_problem(graph, inst.scen_path, k, CostModel())


def test_a_peer_plan_with_a_collision_is_not_solved():
    graph, inst, problem = instance(2)
    a, b = problem.agents
    # both robots jump to robot 0's start at step 1: a vertex conflict the audit must see
    doc = peers.plan_document(problem, "planted", [[a.start, a.start, a.goal], [b.start, a.start, b.goal]])
    row = peers.measured(inst, "planted", 10, graph, 10, doc, 0.1, "")
    assert not row.solved and row.findings and row.soc is None


def test_lacam3_results_are_read_per_agent():
    text = ("agents=2\nsolved=1\ncomp_time=12\ncomp_time_initial_solution=7\nsolution=\n"
            "0:(1,2),(3,4),\n1:(1,3),(3,4)\n")
    seconds, paths = peers.parse_lacam3_result(text, 2)
    assert seconds == pytest.approx(0.007)
    assert paths == [["1,2", "1,3"], ["3,4", "3,4"]]
    assert peers.parse_lacam3_result("solved=0\ncomp_time=30000\n", 2) == (30.0, None)


@pytest.mark.slow
@pytest.mark.skipif(not (REPO.parent / "shared" / "peers" / "pypibt").is_dir()
                    and not (REPO.parent.parent / "shared" / "peers" / "pypibt").is_dir(),
                    reason="pypibt is not next to this checkout")
def test_pypibt_plans_are_converted_and_audited():
    graph, inst, problem = instance(10)
    shared = peers.find_shared(None)
    doc, seconds, note = peers.run_pypibt(shared / "peers", inst, problem, 60, 1000)
    assert doc is not None, note
    row = peers.measured(inst, "pypibt", 60, graph, peers.bfs_lower_bound(graph, problem)[0], doc, seconds, note)
    assert row.solved and row.findings == 0 and row.soc >= row.lower_bound
