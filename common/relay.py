"""``farside relay``: a plain Zenoh router that both sites dial, for when neither can reach
the other (the robot behind carrier NAT, the operator behind a firewall).

    farside remote --connect tcp/RELAY:7447 ──▶ farside relay --listen tcp/0.0.0.0:7447 ◀── farside local --connect tcp/RELAY:7447

It runs no services and holds no state: it routes between the two site routers with the
same router settings they use (``common.zenoh_session``: the short lease, the reconnect
timings, the message cap, room for a link per priority range from each site), plus any
Zenoh JSON5 file given. Its listeners follow ``--link`` like the sites'. It is plain
(no TLS): a listener beyond loopback needs ``--insecure``, as a site's does.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

from common.zenoh_session import ZenohConfig, link_endpoint, open_session

log = logging.getLogger("farside.relay")


@dataclass(frozen=True)
class RelayConfig:
    listen: tuple[str, ...]  # where both sites dial in
    link: str | None = None  # tcp | udp; None: each endpoint's own scheme
    zenoh_config: Path | None = None

    def __post_init__(self) -> None:
        if not self.listen:
            raise ValueError("farside relay needs at least one --listen endpoint (where both sites dial in)")
        if self.link == "quic":
            raise ValueError("farside relay has no TLS identity yet: use --link tcp or udp (see deploy/README.md)")

    def zenoh(self) -> ZenohConfig:
        return ZenohConfig(
            mode="router", listen=tuple(link_endpoint(e, self.link) for e in self.listen), config_file=self.zenoh_config
        )


def run_relay(config: RelayConfig, stop: threading.Event) -> int:
    """Route between the sites until ``stop`` is set."""
    zconf = config.zenoh()
    with open_session(zconf) as session:
        log.info("relay: router %s listening on %s", session.info.zid(), ", ".join(zconf.listen))
        stop.wait()
    return 0
