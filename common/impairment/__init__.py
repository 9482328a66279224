"""Network impairment between the two sites: profiles, and the proxy that applies them.

``parse_profile("lte")`` or ``parse_profile("latency=120ms,jitter=30ms,loss=5%,rate=20mbit")``
gives an :class:`ImpairmentProfile`; an :class:`ImpairmentProxy` on the router-to-router
TCP link applies it and measures what it actually did (``stats()``).
"""

from common.impairment.profile import (
    DEFAULT_PROFILES_FILE,
    DIRECTIONS,
    ImpairmentProfile,
    LinkImpairment,
    load_profiles,
    no_impairment,
    parse_profile,
)
from common.impairment.proxy import ImpairmentProxy, LinkModel, parse_hostport, retransmit_timeout_ms

__all__ = [
    "DEFAULT_PROFILES_FILE",
    "DIRECTIONS",
    "ImpairmentProfile",
    "ImpairmentProxy",
    "LinkImpairment",
    "LinkModel",
    "load_profiles",
    "no_impairment",
    "parse_hostport",
    "parse_profile",
    "retransmit_timeout_ms",
]
