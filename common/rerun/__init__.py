"""Rerun logging for farside: one recording shared by every process of both sites.

``spec`` says where data goes (``--rerun``), ``stream`` is the non-blocking logger each
service holds (``node.rerun``), ``scene`` and ``robot`` turn items into archetypes,
``blueprint`` is the layout, ``entities`` the paths, ``launcher`` what launchers do.
Only ``scene``, ``robot`` and ``blueprint`` import rerun, and only when logging is on.
"""

from common.rerun.spec import RerunSpec, add_rerun_flags, parse_rerun
from common.rerun.stream import RerunLog, RerunRates

__all__ = ["RerunLog", "RerunRates", "RerunSpec", "add_rerun_flags", "parse_rerun"]
