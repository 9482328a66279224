"""The shared entry point of every farside service process.

``farside remote`` / ``farside local`` start each service as
``python -m <module> --connect <site router> --robot R --site S --name N --settings JSON
--state-dir DIR``;
this module parses those flags once, builds the service's typed config, opens the Zenoh
session and the Node, builds the service (one object with ``run(stop)``), announces it alive,
turns SIGTERM/SIGINT into a stop event, and closes all on the way out. A service's ``main``
is the one call ``run_service(argv, TheService, config_type=..., default_name=..., default_site=...)``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from collections.abc import Callable
from typing import Protocol, TypeVar

from common.journal import default_state_dir
from common.keys import Keys
from common.node import Node
from common.processes import EXIT_BAD_SETTINGS
from common.rerun import add_rerun_flags, parse_rerun
from common.rerun.stream import rerun_log_for
from common.settings import from_settings
from common.signals import stop_on_signals
from common.zenoh_session import ZenohConfig, open_session

C = TypeVar("C")


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def service_args(argv: list[str] | None, *, default_name: str, default_site: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=f"farside {default_site} service {default_name}")
    parser.add_argument("--connect", action="append", required=True, help="Zenoh endpoint of this site's router")
    parser.add_argument("--robot", default="youbot")
    parser.add_argument("--site", default=default_site, choices=("remote", "local"))
    parser.add_argument("--name", default=default_name)
    parser.add_argument("--settings", default="{}", help="JSON table of this service's settings")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-level", default="info")
    parser.add_argument(
        "--state-dir",
        default="",
        help="the site's state directory (journals); default: under the user's data directory",
    )
    add_rerun_flags(parser)
    return parser.parse_args(argv)


class Service(Protocol):
    """A service process's one object: built on its Node and config (declaring what it listens
    to, serves and publishes), then run until ``stop``."""

    def run(self, stop: threading.Event) -> None: ...


def run_service(
    argv: list[str] | None,
    service: Callable[[Node, C], Service],
    *,
    config_type: type[C],
    default_name: str,
    default_site: str,
) -> int:
    """A service process's ``main``, one call: parse flags, build the config, open Zenoh,
    build the ``service`` and only then announce it alive (what it serves is declared by the
    time anyone sees it), run it until stopped."""
    args = service_args(argv, default_name=default_name, default_site=default_site)
    setup_logging(args.log_level)
    settings = json.loads(args.settings)
    fields = set(getattr(config_type, "__dataclass_fields__", {}))
    if "seed" in fields:
        settings.setdefault("seed", args.seed)
    if "state_dir" in fields:  # a service that journals: into the site's state directory
        settings.setdefault("state_dir", args.state_dir or str(default_state_dir(args.site)))
    try:
        config = from_settings(config_type, settings)
    except ValueError as exc:  # a typo in the site file or a --set: say which, once, and do not run
        print(f"{args.site}/{args.name}: bad settings: {exc}", file=sys.stderr)
        return EXIT_BAD_SETTINGS
    stop = stop_on_signals(args.name)
    zconf = ZenohConfig(mode="client", connect=tuple(args.connect))
    rerun = rerun_log_for(parse_rerun(args.rerun, args.rerun_id), site=args.site, name=args.name)
    with (
        rerun,
        open_session(zconf) as session,
        Node(session, keys=Keys(args.robot), site=args.site, name=args.name, rerun=rerun, announce=False) as node,
    ):
        running = service(node, config)
        node.announce()
        node.log.info("started")
        running.run(stop)
        node.log.info("stopped")
    return 0


class ServiceThreadFailed(RuntimeError):
    """A worker thread of a service died; the process exits so its supervisor restarts it."""


def start_workers(stop: threading.Event, *targets: Callable[[threading.Event], None]) -> Callable[[], None]:
    """Start each ``target(stop)`` in a thread; a crash in one stops all. Returns ``join``,
    which waits for them and raises ServiceThreadFailed if any crashed."""
    failures: list[str] = []

    def guarded(target: Callable[[threading.Event], None]) -> None:
        try:
            target(stop)
        except Exception:
            logging.getLogger("farside").exception("worker %s crashed", target.__name__)
            failures.append(target.__name__)
            stop.set()

    threads = [threading.Thread(target=guarded, args=(t,), name=t.__name__, daemon=True) for t in targets]
    for t in threads:
        t.start()

    def join() -> None:
        for t in threads:
            t.join()
        if failures:
            raise ServiceThreadFailed(f"worker(s) {', '.join(failures)} crashed")

    return join
