"""deploy/README.md's first walkthrough, run as it is written.

The guide's two shell blocks (the fleet description, then deploy, coordinator, router, swarm,
dispatch, watch) run in bash, word for word, with two exceptions: the ports 7447 and 7448 become
free ones (tests must not take fixed ports), and ``chronofleet`` is this checkout's command line.
If the guide stops giving a working mutual-TLS fleet, this fails.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent
GUIDE = REPO / "deploy" / "README.md"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def walkthrough() -> str:
    """The shell blocks of the guide's section 1, in order."""
    text = GUIDE.read_text()
    section = text[text.index("## 1."):text.index("## 2.")]
    blocks = re.findall(r"```sh\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 2, "section 1 of deploy/README.md should hold the description and the commands"
    return "\n".join(blocks)


def test_the_guide_gives_a_working_mutual_tls_fleet(tmp_path):
    script = walkthrough()
    assert "auth: mtls" in script and "enable_mtls" not in script  # the guide asks for nothing by hand
    ports = {"7447": str(free_port()), "7448": str(free_port())}
    script = re.sub(r"\b(7447|7448)\b", lambda m: ports[m.group(1)], script)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    wrapper = bin_dir / "chronofleet"
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} -m chronofleet.coordinator.cli "$@"\n')
    wrapper.chmod(wrapper.stat().st_mode | stat.S_IEXEC)
    work = tmp_path / "checkout"
    work.mkdir()
    (work / "maps").symlink_to(REPO / "maps")
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    # its own process group: whatever the script leaves running if it fails midway is ended with it
    proc = subprocess.Popen(["bash", "-e", "-c", script], cwd=work, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        proc.wait()
    result = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "tasks: 12 done" in result.stdout, result.stdout + result.stderr
    assert "timeline audit: OK" in result.stdout
    for robot in ("r0", "r3", "r4", "r5"):
        assert re.search(rf"\b{robot}\b.*idle", result.stdout), f"watch does not show {robot} idle:\n{result.stdout}"
