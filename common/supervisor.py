"""Runs one site: its Zenoh router in this process, each service as a supervised child.

A service that exits unexpectedly is reported and restarted (with a growing delay); a
stop (Ctrl-C, SIGTERM) terminates every child, then kills what did not stop in time.
Children get SIGTERM from the kernel if this process dies abruptly, so none is orphaned.
"""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from common.keys import SITES
from common.processes import EXIT_BAD_SETTINGS, start_child, stop_processes

log = logging.getLogger("farside.supervisor")


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    module: str
    settings: dict[str, Any] = field(default_factory=dict)
    enabled: bool = True


@dataclass(frozen=True)
class SiteSpec:
    """One site as data: deploy/<site>_site.toml."""

    site: str
    robot: str
    services: tuple[ServiceSpec, ...]
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None

    def __post_init__(self) -> None:
        if self.site not in SITES:
            raise ValueError(f"site must be one of {SITES}")
        names = [s.name for s in self.services]
        if len(set(names)) != len(names):
            raise ValueError(f"service names must be unique, got {names}")


def load_site(path: Path) -> SiteSpec:
    """Read a site file; anything missing or malformed is a ValueError naming the file."""
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
        router = raw.get("router", {})
        zconf = router.get("zenoh_config")
        services = tuple(
            ServiceSpec(
                name=s["name"], module=s["module"], settings=s.get("settings", {}), enabled=s.get("enabled", True)
            )
            for s in raw.get("service", [])
        )
        site = raw["site"]
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"cannot read site file {path}: {exc}") from None
    except KeyError as exc:
        raise ValueError(f"site file {path}: missing key {exc}") from None
    return SiteSpec(
        site=site,
        robot=raw.get("robot", "youbot"),
        services=services,
        listen=tuple(router.get("listen", ())),
        connect=tuple(router.get("connect", ())),
        zenoh_config=(path.parent / zconf).resolve() if zconf else None,
    )


def with_overrides(spec: SiteSpec, overrides: list[str] | tuple[str, ...]) -> SiteSpec:
    """The site with ``SERVICE.KEY=JSON`` settings overridden (from ``--set``)."""
    services = {s.name: s for s in spec.services}
    for item in overrides:
        target, sep, raw = item.partition("=")
        name, dot, key = target.partition(".")
        if not sep or not dot or not key:
            raise ValueError(f"--set {item!r}: expected SERVICE.KEY=VALUE")
        if name not in services:
            raise ValueError(f"--set {item!r}: no service {name!r} on the {spec.site} site; it has {sorted(services)}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw  # a bare word is a string
        services[name] = replace(services[name], settings={**services[name].settings, key: value})
    return replace(spec, services=tuple(services[s.name] for s in spec.services))


@dataclass
class _Child:
    spec: ServiceSpec
    process: subprocess.Popen | None = None
    restarts: int = 0
    next_start_s: float = 0.0


class SettingsRefused(RuntimeError):
    """A service the operator set (``--set``) refused its settings: the site stops, and says so."""


class Supervisor:
    """Starts, watches and stops the services of one site."""

    def __init__(
        self,
        spec: SiteSpec,
        *,
        router_endpoint: str,
        seed: int = 0,
        log_level: str = "info",
        extra_args: tuple[str, ...] = (),
        set_by_operator: frozenset[str] = frozenset(),
    ) -> None:
        self.spec, self.router_endpoint, self.seed, self.log_level = spec, router_endpoint, seed, log_level
        self.extra_args = extra_args
        self.children = [_Child(s) for s in spec.services if s.enabled]
        self.set_by_operator = set_by_operator  # a bad --set ends the site; a bad site file leaves one service out

    def command(self, spec: ServiceSpec) -> list[str]:
        return [
            sys.executable, "-m", spec.module,
            "--connect", self.router_endpoint,
            "--robot", self.spec.robot,
            "--site", self.spec.site,
            "--name", spec.name,
            "--settings", json.dumps(spec.settings),
            "--seed", str(self.seed),
            "--log-level", self.log_level,
            *self.extra_args,
        ]  # fmt: skip

    def _start(self, child: _Child) -> None:
        child.process = start_child(self.command(child.spec))
        log.info("%s site: started %s (pid %d)", self.spec.site, child.spec.name, child.process.pid)

    def run(self, stop: threading.Event) -> None:
        for child in self.children:
            self._start(child)
        try:
            while not stop.wait(0.2):
                self._watch()
        finally:
            self.shutdown()

    def _watch(self) -> None:
        now = time.monotonic()
        for child in self.children:
            if child.process is None:
                if now >= child.next_start_s:
                    self._start(child)
                continue
            code = child.process.poll()
            if code is None:
                continue
            if code == EXIT_BAD_SETTINGS and child.spec.name in self.set_by_operator:
                raise SettingsRefused(
                    f"service {child.spec.name} refused its settings (above: which one and why); check the --set"
                )
            if code == EXIT_BAD_SETTINGS:  # it would refuse them again: say so once, do not restart
                log.error(
                    "%s site: service %s refused its settings (its log says why); not restarted: "
                    "fix the site file or the --set",
                    self.spec.site,
                    child.spec.name,
                )
                child.process, child.next_start_s = None, math.inf
                continue
            child.restarts += 1
            delay_s = min(0.5 * 2 ** min(child.restarts - 1, 4), 5.0)
            log.error(
                "%s site: service %s exited with code %s; restarting in %.1f s (restart %d)",
                self.spec.site,
                child.spec.name,
                code,
                delay_s,
                child.restarts,
            )
            child.process, child.next_start_s = None, now + delay_s

    def shutdown(self, timeout_s: float = 5.0) -> None:
        stop_processes(
            {f"{self.spec.site} site: {c.spec.name}": c.process for c in self.children if c.process is not None},
            timeout_s=timeout_s,
        )
        log.info("%s site: all services stopped", self.spec.site)
