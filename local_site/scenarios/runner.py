"""How a scenario operator runs as a process: build it, run it, write its JSON report."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from typing import Any, TypeVar

from common.node import Node
from common.service_main import run_service

C = TypeVar("C")


def write_report(report: dict[str, Any], path: str) -> None:
    """The report as JSON to ``path``, or to stdout when no path is given."""
    text = json.dumps(report, indent=2)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")
    else:
        print(text)


def run_scenario(argv: list[str] | None, *, config_type: type[C], scenario: Callable[[Node, C], dict[str, Any]],
                 name: str) -> int:
    """The scenario's ``main``: a local-site process whose config has a ``report_path``."""

    def body(node: Node, config: C, _stop: threading.Event) -> None:
        write_report(scenario(node, config), config.report_path)

    return run_service(argv, config_type=config_type, body=body, default_name=name, default_site="local")
