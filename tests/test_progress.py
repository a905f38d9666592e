"""coordinator.progress: long work shows how far it is, quick work stays quiet."""

import io
import time

from chronofleet.coordinator.progress import ProgressReport, Snapshot


def test_work_done_before_show_after_prints_nothing_not_even_a_final_line():
    stream = io.StringIO()
    with ProgressReport("planning", lambda: Snapshot(0, 10), stream=stream, interactive=False,
                        every_s=0.05, show_after_s=5.0):
        pass
    assert stream.getvalue() == ""


def test_work_that_outlasts_show_after_prints_lines_then_the_final_state():
    stream = io.StringIO()
    done = [0]
    with ProgressReport("planning", lambda: Snapshot(done[0], 10, "s"), stream=stream, interactive=False,
                        every_s=0.05, show_after_s=0.05):
        deadline = time.monotonic() + 10
        while "planning: 0/10 s" not in stream.getvalue() and time.monotonic() < deadline:
            time.sleep(0.01)
        done[0] = 7
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("planning: 0/10 s (")
    assert lines[-1].startswith("planning: 7/10 s (")
