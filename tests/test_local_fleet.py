"""The local fleet harness (coordinator/local_fleet.py) that the demo, the benchmarks and the
end-to-end tests start their processes with: ready means answering, a process that cannot start
says why, and stopping leaves nothing running."""

from __future__ import annotations

from pathlib import Path

import pytest

from chronofleet.coordinator.local_fleet import FleetProcessError, LocalFleet

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"


def test_a_coordinator_answers_once_ready_and_stops_cleanly_on_sigterm(tmp_path):
    with LocalFleet(MAP, tmp_path, fleet="harness", step_seconds=0.1) as fleet:
        daemon = fleet.start_coordinator("--log-level", "info")
        with fleet.session(timeout=30) as session:
            status = fleet.wait_ready(session)
        assert status["robots"] == {} and status["step"] >= 0
    assert daemon.returncode == 0, fleet.log(daemon)  # SIGTERM is a clean shutdown, not a kill
    assert (tmp_path / "coordinator.log").read_text() == fleet.log(daemon) != ""


def test_a_coordinator_that_cannot_start_is_reported_with_its_own_words(tmp_path):
    with LocalFleet(tmp_path / "no-such-map.yaml", tmp_path) as fleet:
        fleet.start_coordinator()
        with pytest.raises(FleetProcessError, match="the coordinator exited with status 2") as failure:
            fleet.session(timeout=30)
    assert "no-such-map.yaml: no such file" in str(failure.value)
