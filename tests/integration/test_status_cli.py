"""``farside status`` (issue 17): every service's health from a terminal, with the reasons a
service gives in words; a journal at fault (a full disk) is printed and exits 1."""

from __future__ import annotations

import subprocess
import time

from common.keys import Keys
from common.node import Node
from common.processes import farside_command, free_port
from common.zenoh_session import ZenohConfig, open_session


def _status(endpoint: str, robot: str) -> subprocess.CompletedProcess:
    cmd = farside_command("status", "--connect", endpoint, "--robot", robot, "--listen", "3")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def test_status_prints_each_service_and_a_journal_fault_with_its_reason() -> None:
    ep, robot = f"tcp/127.0.0.1:{free_port()}", f"status{time.time_ns() % 10**8}"
    with (
        open_session(ZenohConfig(mode="router", listen=(ep,))) as session,
        Node(session, keys=Keys(robot), site="local", name="teaching") as teaching,
        Node(session, keys=Keys(robot), site="local", name="planning") as planning,
    ):
        teaching.notes["journal"] = "ok"
        planning.notes["journal"] = "off: nothing is kept on disk"
        fine = _status(ep, robot)
        assert fine.returncode == 0, fine.stdout + fine.stderr
        assert "local/teaching" in fine.stdout and "local/planning" in fine.stdout
        full = "cannot write /state/teaching/path.journal: ENOSPC (No space left on device)"
        teaching.notes["journal"] = full
        planning.notes["task"] = "restored after a restart: confirm plan abc to resume, or cancel"
        faulty = _status(ep, robot)
        assert faulty.returncode == 1, faulty.stdout + faulty.stderr
        assert f"journal: {full}" in faulty.stdout and "confirm plan abc to resume" in faulty.stdout
