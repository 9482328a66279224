"""Opening Zenoh sessions the way farside needs them.

Each site runs one Zenoh *router* inside its supervisor process; the site's services are
*clients* of that router, so everything that crosses between sites goes router to router
(one link to secure, impair and watch). The local router connects to the remote one.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

MODES = ("peer", "client", "router")

# Why these defaults (see shared LIBRARY-FACTS): a short lease makes a silent link or a hung
# process visible in ~1 s instead of ~10 s; a short connect retry lets sessions resume
# ~10 ms after a router comes back instead of up to 4 s; large frames under DROP
# congestion control need more than the 1 ms default wait, or they are silently lost.
LEASE_MS = 1000
# The routers' lease on the link between the sites, on a long link: one TCP retransmission
# stalls the stream for at least a round trip (RTO >= max(200 ms, RTT)), so over a satellite
# (300 ms each way) a 1 s lease lapsed on ordinary loss and the session closed and re-opened
# over and over (28 connections in 3 min, the robot's services never seen from the operator's
# site, control never granted). The robot's own watches (the operator heartbeat's 200 ms,
# the deadman, the cmd_vel timeout) do not depend on it.
LINK_LEASE_ROUND_TRIPS = 6
# ...and never below this: TCP backs off a segment lost twice or three times to 3 or 7 RTOs
# (RTO >= 200 ms), so at 10 % loss a video link stalled past a 1 s lease every few seconds
# even on a LAN, and the whole session between the sites closed (all of the robot's services
# "gone", programs unanswered). A cut is still seen at once by the robot's 200 ms heartbeat.
LINK_LEASE_MIN_MS = 3000
RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
WAIT_BEFORE_DROP_US = 50_000
# A small kernel send buffer keeps the backlog in Zenoh's own queues, where DROP congestion
# control discards stale frames and priorities let commands pass; the default buffer held
# seconds of video on a capped link, so latency built up (measured ~5.7 s at 4 Mbit/s).
TCP_SNDBUF_BYTES = 131_072
# Zenoh's cap on one reassembled message (its default is 1 GiB): farside's largest message is
# a frame of at most 8 MiB (common.messages.MAX_IMAGE_BYTES), so a 200 MB "frame" is dropped
# by the transport before any Python code sees it.
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
# A router dials the other site's router on one link per priority range, so a command never
# waits behind video in one TCP stream's bytes (head-of-line blocking, and the kernel send
# buffer full of frames): priorities 1-4 (REAL_TIME .. DATA_HIGH: STOP, heartbeats, targets,
# requests and their replies, robot state) and 5-7 (DATA .. BACKGROUND: frames, health, paths).
# Measured through the `congested` proxy (4 Mbit/s, 40 ms) with ~10 Mbit/s of video offered:
# command round trip p50 1535 ms on one link, 213 ms on two (load average ~23, both runs).
# Not 0-4: CONTROL (Zenoh's declarations, interests, link state) is in no range, so Zenoh sends
# it on the first link it holds; naming it in the command link's range looked tidier, but two
# routers dialling a relay then never exchanged data in 4 of 24 trials (0 of 24 with 1-4).
PRIORITY_LINKS = ("1-4", "5-7")
MAX_LINKS = 4  # links one peer may open to a router: the priority links, and room for a reconnect
# Reliable UDP (QUIC without TLS; ``quic/`` with it): one stream per priority on one link, so
# no head-of-line blocking between priorities. Not ``mixed_rel=1`` (best-effort samples as QUIC
# datagrams): farside's publishers are best effort (Zenoh's default), so every frame went as
# datagrams, a fragment lost lost the frame, and under loss the link itself dropped. Two
# routers through the datagram relay at 10 % loss, 20 ms, 200 KB frames at 30 Hz, five 12-15 s
# runs each: with it 0 frames, 2 runs with the session lost and re-made, pings p50 111-161 ms;
# without it no session lost, pings p50 86-118 ms (load 45-80). Stale frames are still dropped
# in Zenoh's queue (DROP congestion control), as on TCP.
UDP_LINK_OPTIONS = "rel=1;multistream=1"
# How long one attempt to open a link may take before the router gives it up and dials again,
# when it dials over UDP (QUIC). Zenoh's default is 10 s; QUIC's first packet is retransmitted
# after 1 s, then 2 s, 4 s (quinn's initial RTT of 333 ms, not configurable through Zenoh), and
# an attempt made while the path is down keeps backing off after the path is back. Measured in
# the netns lab (two routers, veth down for 5 s, three cuts each, load 40-70): state flowed
# again 2.8-3.2 s after the restore with the default, 1.1-1.4 s with 4 s. TCP fails at once on
# an unreachable network and dials again within the retry period, so it keeps the default.
# 4 s still fits a QUIC open over a satellite round trip (~3 round trips of 600 ms).
UDP_OPEN_TIMEOUT_MS = 4000
_UDP_OPTION_NAMES = ("rel", "multistream", "mixed_rel")  # ours to set on a udp/ or quic/ link


def link_lease_ms(one_way_ms: float) -> int:
    """The lease the routers announce on a link of ``one_way_ms`` worst one-way delay:
    LINK_LEASE_MIN_MS, or LINK_LEASE_ROUND_TRIPS round trips if that is longer."""
    return int(max(LINK_LEASE_MIN_MS, LINK_LEASE_ROUND_TRIPS * 2 * one_way_ms))


def priority_links(endpoint: str) -> tuple[str, ...]:
    """The endpoints a router dials for ``endpoint``: one per priority range. Over TCP and
    TLS that avoids one stream's head-of-line blocking; over reliable UDP and QUIC, whose
    streams already avoid it, each link still has a congestion window of its own, so
    commands do not starve behind video when loss shrinks the window. An endpoint that
    already names its ``prio`` is the caller's choice."""
    address, sep, config = endpoint.partition("#")
    if not address.startswith(("tcp/", "tls/", "udp/", "quic/")) or "prio=" in address:
        return (endpoint,)
    glue = ";" if "?" in address else "?"
    return tuple(f"{address}{glue}prio={r}{sep}{config}" for r in PRIORITY_LINKS)


# The link between the sites, by transport: ``tcp`` (``tls/`` with --secure) or reliable UDP
# (``udp/``; ``quic/`` with --secure, QUIC with the site certificates). ``quic`` names the
# secure UDP link directly, so it needs the certificates.
LINKS = ("tcp", "udp", "quic")
_SCHEMES = {"tcp": "tcp", "tls": "tcp", "udp": "udp", "quic": "udp"}  # scheme -> transport
_SECURE_SCHEMES = {"tcp": "tls", "udp": "quic"}


def split_endpoint(endpoint: str) -> tuple[str, str, int, str]:
    """``scheme/HOST:PORT?options#config`` -> (scheme, host, port, the rest from ``?`` or ``#`` on);
    a malformed endpoint is a ValueError."""
    scheme, slash, rest = endpoint.partition("/")
    cut = min((i for i in (rest.find("?"), rest.find("#")) if i >= 0), default=len(rest))
    address, tail = rest[:cut], rest[cut:]
    host, colon, port = address.rpartition(":")
    if not slash or not colon or not host or not port.isdigit():
        raise ValueError(f"expected an endpoint like tcp/HOST:PORT, not {endpoint!r}")
    return scheme, host, int(port), tail


def link_of(endpoint: str) -> str:
    """The transport of a link endpoint: ``tcp`` (tcp/, tls/) or ``udp`` (udp/, quic/)."""
    scheme = endpoint.partition("/")[0]
    if scheme not in _SCHEMES:
        raise ValueError(f"the link between the sites is tcp/, tls/, udp/ or quic/, not {endpoint!r}")
    return _SCHEMES[scheme]


def link_endpoint(endpoint: str, link: str | None = None, *, secure: bool = False) -> str:
    """``endpoint`` as the link between the sites: over ``link`` (None: its own scheme's
    transport), TLS (``tls/``, ``quic/``) when ``secure``; a UDP link always reliable, with a
    stream per priority (:data:`UDP_LINK_OPTIONS`). A ValueError says why it cannot be."""
    if link is not None and link not in LINKS:
        raise ValueError(f"--link must be one of {LINKS}, not {link!r}")
    if link == "quic" and not secure:
        raise ValueError(
            "--link quic is UDP with TLS and needs the site certificates (--secure DIR); "
            "--link udp is the same link without TLS"
        )
    scheme, host, port, tail = split_endpoint(endpoint)
    transport = "udp" if link == "quic" else link or link_of(endpoint)
    # Not secure and no --link: the scheme stands (tls/ or quic/ with a Zenoh file's own TLS).
    new_scheme = _SECURE_SCHEMES[transport] if secure else scheme if link is None else transport
    options, hash_, config = tail.partition("#")
    udp_options = UDP_LINK_OPTIONS.split(";")
    opts = [o for o in options.lstrip("?").split(";") if o and o.split("=")[0] not in _UDP_OPTION_NAMES]
    if transport == "udp":
        opts = [*udp_options, *opts]
    return f"{new_scheme}/{host}:{port}" + (f"?{';'.join(opts)}" if opts else "") + hash_ + config


def readdress(endpoint: str, host: str, port: int) -> str:
    """``endpoint`` with another host and port, its scheme and options kept (e.g. through a proxy)."""
    scheme, _, _, tail = split_endpoint(endpoint)
    return f"{scheme}/{host}:{port}{tail}"


@dataclass(frozen=True)
class ZenohConfig:
    """How one process joins the Zenoh network."""

    mode: str = "client"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: Path | None = None  # a Zenoh JSON5 file; the fields above override it
    lease_ms: int = LEASE_MS
    # Off by default: with shared memory, processes on one host hand frames over outside
    # the TCP link, so a one-machine run (the demo, the tests, the benchmark) would not take
    # the path two hosts take, and link impairment would miss the frames.
    shared_memory: bool = False
    extra: dict[str, object] = field(default_factory=dict)  # raw "path": value overrides

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {MODES}, not {self.mode!r}")
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise ValueError("a zenoh client needs at least one --connect endpoint")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"zenoh config file {self.config_file} does not exist")
        if self.lease_ms <= 0:
            raise ValueError("lease_ms must be positive")

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        settings: dict[str, object] = {
            "mode": self.mode,
            "scouting/multicast/enabled": self.multicast_scouting,
            "scouting/delay": 0,
            "transport/link/tx/lease": self.lease_ms,
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop": WAIT_BEFORE_DROP_US,
            "connect/retry": RETRY,
            "listen/retry": RETRY,
            "transport/shared_memory/enabled": self.shared_memory,
            "transport/link/tcp/so_sndbuf": TCP_SNDBUF_BYTES,
            "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
            "transport/unicast/max_links": MAX_LINKS,
        }
        if self.listen:
            settings["listen/endpoints"] = list(self.listen)
        elif self.mode != "router":
            settings["listen/endpoints"] = []  # clients and peers accept no connections
        if self.connect:  # a router dials another site's router: one link per priority range
            links = (
                [e for c in self.connect for e in priority_links(c)] if self.mode == "router" else list(self.connect)
            )
            settings["connect/endpoints"] = links
            if any(e.startswith(("udp/", "quic/")) for e in links):
                settings["transport/unicast/open_timeout"] = UDP_OPEN_TIMEOUT_MS
        settings.update(self.extra)
        for path, value in settings.items():
            conf.insert_json5(path, json.dumps(value))
        return conf


def open_session(config: ZenohConfig, *, wait_s: float = 30.0) -> zenoh.Session:
    """Open a session; the caller closes it (use ``with``).

    A client whose router is not up yet (a site starting, a router restarting) keeps
    trying for ``wait_s`` instead of failing at once; after that the ZError propagates.
    """
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(config.to_zenoh())
        except zenoh.ZError:
            if config.mode != "client" or time.monotonic() >= deadline:
                raise
            time.sleep(0.1)
