"""How a scenario operator runs as a process: build it, run it, write its JSON report.

A stop (Ctrl-C, SIGTERM, the demo ending) interrupts the scenario wherever it is: its
waits wake on the stop event and raise :class:`Interrupted`, and the report of what was
done so far is written with ``"interrupted": true`` and the stage it was in. The scenario
runs in a worker thread so that a call that cannot be woken (a request waiting for its
timeout) delays the report by at most ``REPORT_GRACE_S``.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from common.node import Node, wait_for
from common.service_main import run_service

C = TypeVar("C")
REPORT_GRACE_S = 0.5  # how long a stopped scenario may take to reach its next wait

log = logging.getLogger("farside.local.scenario")


class Interrupted(Exception):
    """The scenario was stopped before it finished."""


class Pace:
    """A scenario's waits and pauses, woken by the stop event: each raises Interrupted once
    the stop is set. ``stage`` names what the scenario is doing, for the report."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.stage = "startup"

    def check(self) -> None:
        if self.stop.is_set():
            raise Interrupted(self.stage)

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float, period_s: float = 0.01) -> bool:
        """``predicate()`` became true within ``timeout_s``; Interrupted on a stop."""
        done = wait_for(lambda: self.stop.is_set() or predicate(), timeout_s, period_s)
        self.check()
        return done

    def sleep(self, seconds: float) -> None:
        if self.stop.wait(seconds):
            raise Interrupted(self.stage)


class Scenario(Protocol):
    def run(self) -> dict[str, Any]:
        """The whole scenario; its report."""

    def report_so_far(self) -> dict[str, Any]:
        """The report of what was done before a stop (may run while ``run`` still does)."""


def write_report(report: dict[str, Any], path: str) -> None:
    """The report as JSON to ``path``, or to stdout when no path is given."""
    text = json.dumps(report, indent=2)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")
    else:
        print(text)


def interrupted_report(scenario: Scenario, pace: Pace) -> dict[str, Any]:
    try:
        report = scenario.report_so_far()
    except Exception as exc:  # scoring half-gathered data can fail; the stop must still be reported
        log.exception("the interrupted scenario's report failed")
        report = {"error": f"report of the interrupted scenario failed: {exc!r}"}
    return {**report, "success": False, "interrupted": True, "interrupted_stage": pace.stage}


def run_until_stopped(scenario: Scenario, pace: Pace) -> dict[str, Any]:
    """The scenario's report: complete, or marked interrupted if the stop came first."""
    finished: list[dict[str, Any]] = []

    def work() -> None:
        try:
            finished.append({**scenario.run(), "interrupted": False})
        except Interrupted:
            pass  # the main thread writes the interrupted report
        except Exception as exc:  # a crash is reported as one, with what was done before it
            log.exception("the scenario crashed in %s", pace.stage)
            finished.append({**interrupted_report(scenario, pace), "interrupted": False, "error": f"crashed: {exc!r}"})
        finally:
            pace.stop.set()  # finished or not, the main thread goes on

    # Daemon: a call that ignores the stop must not hold the process at exit.
    worker = threading.Thread(target=work, name="scenario", daemon=True)
    worker.start()
    pace.stop.wait()
    worker.join(REPORT_GRACE_S)
    if finished:
        return finished[0]
    if worker.is_alive():
        log.warning("scenario still in %s %.1f s after the stop; reporting without it", pace.stage, REPORT_GRACE_S)
    return interrupted_report(scenario, pace)


def run_scenario(
    argv: list[str] | None, *, config_type: type[C], scenario: Callable[[Node, C, Pace], Scenario], name: str
) -> int:
    """The scenario's ``main``: a local-site process whose config has a ``report_path``."""

    class Operator:  # the simulated operator, as a service: run until done or stopped, then report
        def __init__(self, node: Node, config: C) -> None:
            self.node, self.config = node, config

        def run(self, stop: threading.Event) -> None:
            pace = Pace(stop)
            report = run_until_stopped(scenario(self.node, self.config, pace), pace)
            write_report(report, self.config.report_path)
            if report["interrupted"]:
                self.node.log.warning("interrupted in %s; report written", pace.stage)

    return run_service(argv, Operator, config_type=config_type, default_name=name, default_site="local")
