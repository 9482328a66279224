"""Ctrl-C (SIGINT) or SIGKILL at any moment leaves nothing running (issue 18).

Each case starts a real ``farside`` process tree in a session of its own, marked through
its environment, waits for a moment of the run on its log, sends the signal, and then
finds through /proc every process that carried the mark (services, scenario operators,
the simulated IMU, at any depth, reparented or not) and the ports they held. After
SIGINT the demo's report must exist and say it was interrupted, and where.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from common.processes import farside_command, free_port
from tests.process_tree import Launched, kill_marked, launch, ports_of, ports_still_open


STOP_BUDGET_S = 3.0  # the issue: the whole demo is gone within 3 s of Ctrl-C
KILL_BUDGET_S = 5.0  # after any signal, nothing is left 5 s later


@contextmanager
def launched(*command: str) -> Iterator[Launched]:
    run = launch(command)
    try:
        yield run
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
        kill_marked(run.mark)  # a failed case must not poison the next one
        run.proc.wait(5.0)


def stop_at(
    run: Launched, moment: str, signum: int, *, group: bool = False, timeout_s: float = 120.0, after_s: float = 0.5
) -> float:
    """``after_s`` after the first log line matching ``moment`` (on a busy host the process
    that logged it may need that long to move on), send ``signum`` (to the process group as
    Ctrl-C in a terminal does, or to the top process only); seconds until nothing is left."""
    assert run.wait_line(moment, timeout_s), f"never reached {moment!r}:\n{run.tail()}"
    time.sleep(after_s)
    pids = run.pids()
    ports = ports_of(list(pids))
    assert pids and ports, f"nothing running at {moment!r}?"
    (os.killpg if group else os.kill)(run.proc.pid, signum)
    gone_s, left = run.wait_all_gone(KILL_BUDGET_S)
    assert not left, (
        f"{signal.Signals(signum).name} at {moment!r}: still running {KILL_BUDGET_S} s later: {left}\n{run.tail()}"
    )
    assert not ports_still_open(ports, run.mark), ports
    run.proc.wait(1.0)  # a zombie until reaped here
    print(
        f"{signal.Signals(signum).name} at {moment!r}: {len(pids)} processes, {len(ports)} ports, all gone in {gone_s:.2f} s"
    )
    return gone_s


def farside(*args: str) -> list[str]:
    return farside_command(*args, log_level="info")  # the moments are read off the log


def demo(scenario: str, report: Path, *extra: str) -> tuple[str, ...]:
    rerun = () if "--rerun" in extra else ("--rerun", "off")
    return tuple(farside("demo", "--scenario", scenario, *rerun, "--report", str(report), *extra))


# (scenario, the moment on the log, the stage the report must name)
INTERRUPTS = [
    ("check", r"check sites_up .* ok", "arm_by_program"),
    ("weld-path", r"sim_imu: sending to", "attitude_teaching"),
    ("pick-place", r"planning: route \S+ sent", "task"),  # the base driving to the first object
]


@pytest.mark.parametrize(("scenario", "moment", "stage"), INTERRUPTS, ids=[i[0] for i in INTERRUPTS])
def test_ctrl_c_stops_the_demo_and_reports(tmp_path: Path, scenario: str, moment: str, stage: str) -> None:
    report, recording = tmp_path / "report.json", tmp_path / "demo.rrd"
    extra = ("--clutter", "easy", "--objects", "1") if scenario == "pick-place" else ()
    rerun = ("--rerun", "save", str(recording)) if scenario == "check" else ("--rerun", "off")
    with launched(*demo(scenario, report, *extra, *rerun)) as run:
        gone_s = stop_at(run, moment, signal.SIGINT, group=True, timeout_s=240.0)
        assert run.proc.returncode == 130, run.tail()
    assert gone_s < STOP_BUDGET_S, f"{gone_s:.2f} s from Ctrl-C to nothing left:\n{run.tail(30)}"
    written = json.loads(report.read_text())
    assert written["interrupted"] is True and written["success"] is False
    assert written["interrupted_stage"] == stage, written
    if scenario == "check":
        assert recording.stat().st_size > 10_000, "no Rerun recording after Ctrl-C"


def test_sigint_to_the_demo_alone(tmp_path: Path) -> None:
    """`kill -INT <demo pid>`: the demo must pass the stop on; its children heard nothing."""
    report = tmp_path / "report.json"
    with launched(*demo("weld-path", report)) as run:
        gone_s = stop_at(run, r"run \S+: registering", signal.SIGINT)
    assert gone_s < STOP_BUDGET_S, f"{gone_s:.2f} s from SIGINT to nothing left:\n{run.tail(30)}"
    written = json.loads(report.read_text())
    assert written["interrupted"] is True and written["interrupted_stage"] == "registration", written


KILLS = [
    ("check", r"check gripper "),  # driving the base around its square
    ("pick-place", r"planning: route \S+ sent"),  # driving to the first object
]


@pytest.mark.parametrize(("scenario", "moment"), KILLS, ids=[k[0] for k in KILLS])
def test_sigkill_of_the_demo_leaves_nothing(tmp_path: Path, scenario: str, moment: str) -> None:
    extra = ("--clutter", "easy", "--objects", "1") if scenario == "pick-place" else ()
    with launched(*demo(scenario, tmp_path / "report.json", *extra)) as run:
        stop_at(run, moment, signal.SIGKILL)


def test_sigkill_of_the_scenario_then_of_the_demo(tmp_path: Path) -> None:
    """The original report: the operator killed mid-teaching, its simulated IMU orphaned;
    then the demo killed too: nothing of either may remain."""
    with launched(*demo("weld-path", tmp_path / "report.json")) as run:
        assert run.wait_line(r"sim_imu: sending to", 180.0), run.tail()
        scenario = [p for p, cmd in run.pids().items() if "local_site.scenarios.weld_path" in cmd]
        device = [p for p, cmd in run.pids().items() if "local_site.devices.sim_imu" in cmd]
        assert len(scenario) == 1 and len(device) == 1, run.pids()
        os.kill(scenario[0], signal.SIGKILL)
        deadline = time.monotonic() + KILL_BUDGET_S
        while device[0] in run.pids() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert device[0] not in run.pids(), "the simulated IMU outlived its scenario"
        stop_at(run, r"", signal.SIGKILL, after_s=0.0)


@pytest.mark.parametrize(
    "remote_signal", [signal.SIGINT, signal.SIGKILL], ids=["remote-int-local-kill", "remote-kill-local-int"]
)
def test_sites_stop_on_either_signal(remote_signal: int) -> None:
    remote_ep, local_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    local_signal = signal.SIGKILL if remote_signal == signal.SIGINT else signal.SIGINT
    with (
        launched(*farside("remote", "--listen", remote_ep)) as remote,
        launched(*farside("local", "--connect", remote_ep, "--listen", local_ep)) as local,
    ):
        for run, sig in ((remote, remote_signal), (local, local_signal)):
            # Every service started (the supervisor logs each) and the operator seen.
            assert remote.wait_line(r"operator site: \S+ is up", 120.0), remote.tail()
            stop_at(run, r"", sig)
