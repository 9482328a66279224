"""``farside relay``: a Zenoh router that both sites dial, for when neither can reach the
other (the robot behind carrier NAT, the operator behind a firewall).

    farside remote --connect tls/RELAY:7447 ──▶ farside relay --secure DIR --listen tcp/0.0.0.0:7447 ◀── farside local --connect tls/RELAY:7447

It runs no services and holds no state: it routes between the two site routers with the
same router settings they use (``common.zenoh_session``: the short lease, the reconnect
timings, the message cap, room for a link per priority range from each site), plus any
Zenoh JSON5 file given. Its listeners follow ``--link`` like the sites'. With ``--secure
DIR`` it listens on TLS (``tls/``, or ``quic/`` over UDP) with the relay identity of ``farside
certs``, checks both sites' certificates against the CA and admits only the two sites
(``common.security.acl.peers_acl``); the remote router takes what it forwards as the local
site's. Plain, a listener beyond loopback needs ``--insecure``, as a site's does.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

from common.security.certs import CertDir
from common.security.zenoh_tls import relay_router_settings
from common.zenoh_session import ZenohConfig, link_endpoint, open_session

log = logging.getLogger("farside.relay")


@dataclass(frozen=True)
class RelayConfig:
    listen: tuple[str, ...]  # where both sites dial in
    link: str | None = None  # tcp | udp | quic; None: each endpoint's own scheme
    zenoh_config: Path | None = None
    secure: Path | None = None  # a `farside certs` directory holding ca.pem and the relay identity

    def __post_init__(self) -> None:
        if not self.listen:
            raise ValueError("farside relay needs at least one --listen endpoint (where both sites dial in)")
        for endpoint in self.listen:
            link_endpoint(endpoint, self.link, secure=self.secure is not None)  # a ValueError says why not

    def zenoh(self) -> ZenohConfig:
        secure = self.secure is not None
        extra = relay_router_settings(CertDir(self.secure)) if self.secure is not None else {}
        return ZenohConfig(
            mode="router",
            listen=tuple(link_endpoint(e, self.link, secure=secure) for e in self.listen),
            config_file=self.zenoh_config,
            extra=extra,
        )


def run_relay(config: RelayConfig, stop: threading.Event) -> int:
    """Route between the sites until ``stop`` is set."""
    zconf = config.zenoh()
    with open_session(zconf) as session:
        log.info(
            "relay: router %s listening on %s%s",
            session.info.zid(),
            ", ".join(zconf.listen),
            f" (TLS, certificates from {config.secure})" if config.secure else "",
        )
        stop.wait()
    return 0
