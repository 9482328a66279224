"""The remote site's Zenoh access control: default deny, per identity, per key.

Identities are the certificate common names of ``common.security.certs``, checked by the
remote router on its TLS (mutually authenticated) links. The remote site's own services
reach the router on a loopback plain-TCP listener and are allowed everything: they are
on the robot's host, which is trusted. Ingress is what a peer sends to the robot side;
egress is what the robot side sends to the peer.
"""

from __future__ import annotations

from common import wiring
from common.keys import Keys
from common.security.certs import IDENTITIES

ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "declare_queryable",
    "query",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
# What a reader must be able to send to the router to receive data: its declarations.
READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
IN_SITE_PROTOCOL = "tcp"  # the remote router's only plain-TCP listener is on 127.0.0.1


def command_puts(keys: Keys) -> list[str]:
    """Streams only the operator's site may publish to the robot side: those a local service
    publishes and a remote one subscribes, in ``common.wiring``."""
    return wiring.crossing(keys, kind="stream")


def command_queries(keys: Keys) -> list[str]:
    """Requests only the operator's site may send to the robot side (``common.wiring``)."""
    return wiring.crossing(keys, kind="request")


def monitor_reads(keys: Keys) -> list[str]:
    """What the monitoring identity may read: robot state, frames, status, presence, health."""
    return [
        keys.arm_state,
        keys.arm_program_status,
        keys.base_odom,
        f"{keys.root}/camera/**",
        f"{keys.root}/health/**",
        f"{keys.root}/alive/**",
    ]


def remote_acl(keys: Keys) -> dict[str, object]:
    """The ``access_control`` section of the remote router's Zenoh config."""
    everything = [f"{keys.root}/**"]
    rules = [
        _rule("in_site_all", ALL_MESSAGES, ["ingress", "egress"], ["**"]),
        # the local site: commands in, declarations so it can read; everything of this robot out
        _rule("local_commands", ["put"], ["ingress"], command_puts(keys)),
        _rule("local_requests", ["query"], ["ingress"], command_queries(keys)),
        _rule("local_reads", READ_MESSAGES, ["ingress"], everything),
        _rule("local_presence", ["liveliness_token"], ["ingress"], [f"{keys.root}/alive/local/**"]),
        _rule("local_out", ALL_MESSAGES, ["egress"], everything),
        # the monitoring identity: declarations in, state and frames out; nothing else
        _rule("monitor_reads", READ_MESSAGES, ["ingress"], monitor_reads(keys)),
        _rule("monitor_out", ["put", "reply", "liveliness_token"], ["egress"], monitor_reads(keys)),
    ]
    subjects = [
        {"id": "in_site", "link_protocols": [IN_SITE_PROTOCOL]},
        # The relay forwards the local site's traffic, and its own ACL admits only the two sites.
        {"id": "local_site", "cert_common_names": [IDENTITIES["local"], IDENTITIES["relay"]]},
        {"id": "monitor", "cert_common_names": [IDENTITIES["monitor"]]},
    ]
    policies = [
        {"id": "in_site", "rules": ["in_site_all"], "subjects": ["in_site"]},
        {
            "id": "local_site",
            "subjects": ["local_site"],
            "rules": ["local_commands", "local_requests", "local_reads", "local_presence", "local_out"],
        },
        {"id": "monitor", "subjects": ["monitor"], "rules": ["monitor_reads", "monitor_out"]},
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def peers_acl(peers: tuple[str, ...]) -> dict[str, object]:
    """The ``access_control`` of a router that admits only ``peers`` (identity names) over TLS,
    and its own services on loopback TCP: the local router (whom a robot dials out to, or the
    relay forwards for) and the relay (the two sites). Default deny: any other certificate of
    the CA, the monitor's among them, can send nothing through it to the robot."""
    rules = [_rule("all", ALL_MESSAGES, ["ingress", "egress"], ["**"])]
    subjects = [
        {"id": "in_site", "link_protocols": [IN_SITE_PROTOCOL]},
        {"id": "peers", "cert_common_names": [IDENTITIES[p] for p in peers]},
    ]
    policies = [{"id": "peers", "rules": ["all"], "subjects": ["in_site", "peers"]}]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict[str, object]:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}
