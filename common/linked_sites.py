"""Both sites on this machine, as two hosts would run them: remote ← (impairment proxy) ← local.

The one way the demo, the benchmark and the tests start a pair of sites: each site its
own ``farside`` process tree with its own router on a free loopback port, the local
router connected to the remote one either directly or through the impairment proxy that
fits the link (TCP proxy, or the datagram relay for a UDP link). The link and ``--secure``
are passed to both sites as flags, so they build their endpoints exactly as
``farside remote/local --link ... --secure ...`` on two hosts would.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from common.impairment.for_link import LinkProxy, link_proxy, through
from common.impairment.profile import ImpairmentProfile
from common.processes import farside_command, free_port, start_child, stop_processes
from common.security.certs import CertDir
from common.zenoh_session import link_endpoint, link_lease_ms


@dataclass
class LinkedSites:
    remote_endpoint: str  # the remote site's router, on the link between the sites (tls/ or quic/ when secure)
    local_endpoint: str  # the local site's router (the operator's clients connect here)
    remote: subprocess.Popen
    local: subprocess.Popen
    proxy: LinkProxy | None  # on the router-to-router link, if the link is impaired
    stopped_cleanly: bool = True  # after exit: False if a site had to be killed
    # Processes the caller started beside the sites (a scenario operator), stopped with them,
    # all at once: none needs another to stop first.
    companions: dict[str, subprocess.Popen] = field(default_factory=dict)


def site_link_args(
    *, link: str | None, secure: CertDir | None, impairment: ImpairmentProfile | None = None
) -> tuple[str, ...]:
    """The flags both sites of a pair take for their link (its lease fits an impaired link's delays)."""
    lease = ("--link-lease-ms", str(link_lease_ms(worst_one_way_ms(impairment)))) if impairment else ()
    return (*(("--link", link) if link else ()), *(("--secure", str(secure.path)) if secure else ()), *lease)


def worst_one_way_ms(impairment: ImpairmentProfile) -> float:
    """The longer direction's delay, three jitters out."""
    return max(d.latency_ms + 3 * d.jitter_ms for d in (impairment.to_remote, impairment.to_local))


@contextmanager
def linked_sites(
    *,
    impairment: ImpairmentProfile | None = None,
    seed: int = 0,
    log_level: str = "warning",
    link: str | None = None,
    secure: CertDir | None = None,
    stop_timeout_s: float = 15.0,
    remote_args: tuple[str, ...] = (),
    local_args: tuple[str, ...] = (),
) -> Iterator[LinkedSites]:
    """Start the remote site, the proxy (with ``impairment``) and the local site over ``link``
    (tcp, udp or quic; None: tcp), with TLS when ``secure``; stop all on exit."""
    remote_ep = link_endpoint(
        f"tcp/127.0.0.1:{free_port()}", link, secure=secure is not None
    )  # a ValueError before anything starts
    local_ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    state = tempfile.mkdtemp(prefix="farside-state-")  # each pair a new world: journals (issue 17) of its own
    common = ("--seed", str(seed), *site_link_args(link=link, secure=secure, impairment=impairment))
    remote = start_child(
        farside_command(
            "remote",
            "--listen",
            remote_ep,
            *common,
            "--state-dir",
            f"{state}/remote",
            *remote_args,
            log_level=log_level,
        ),
        env=env,
    )
    proxy = local = sites = None
    try:
        link_ep = remote_ep
        if impairment is not None:
            proxy = link_proxy(remote_ep, listen=("127.0.0.1", 0), profile=impairment).start()
            link_ep = through(proxy, remote_ep)
        local = start_child(
            farside_command(
                "local",
                "--connect",
                link_ep,
                "--listen",
                local_ep,
                *common,
                "--state-dir",
                f"{state}/local",
                *local_args,
                log_level=log_level,
            ),
            env=env,
        )
        sites = LinkedSites(remote_ep, local_ep, remote, local, proxy)
        yield sites
    finally:
        running = {**(sites.companions if sites else {}), "local site": local, "remote site": remote}
        clean = all(
            stop_processes({k: p for k, p in running.items() if p is not None}, timeout_s=stop_timeout_s).values()
        )
        if proxy is not None:
            proxy.stop()
        shutil.rmtree(state, ignore_errors=True)
        if sites is not None:
            sites.stopped_cleanly = clean
