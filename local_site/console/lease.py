"""The console's control lease: one page at a time may move the robot; the others watch.

The rules are common/control_lease.py (the robot's driver runs the same ones). Here the
lease binds to one page of one logged-in session (``Holder``): a second browser is a second
operator, and a second tab of the same login is a second page, so two tabs never stream at
once. The page holding it keeps it by sending input or heartbeats. The console claims the
robot's own lease on behalf of that page (teleop.py), as ``Holder.robot_holder``.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.control_lease import ControlLease as _Lease


@dataclass(frozen=True)
class Holder:
    operator_id: str  # the session's identity (access.Operator), shown to the others
    page_id: int  # which of that session's pages

    @property
    def label(self) -> str:
        return f"{self.operator_id} (page {self.page_id})"

    @property
    def robot_holder(self) -> str:
        """The name the console claims the robot's lease under for this page."""
        return f"console:{self.operator_id}:page{self.page_id}"


class ControlLease(_Lease[Holder]):
    def status(self, who: Holder) -> dict[str, object]:
        """What a page shows: who holds control, whether it is this page."""
        holder = self.current()
        return {
            "holder": holder.label if holder else None,
            "mine": holder == who,
            "held_s": round(self.held_s(), 1) if holder else None,
            "timeout_s": self.timeout_s,
        }
