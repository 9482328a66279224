"""The control lease: one console page at a time may move the robot; the others watch.

Pure rules with an injected clock, so they are tested without a browser. The lease binds
to one page of one logged-in session (``Holder``): a second browser is a second operator,
and a second tab of the same login is a second page, so two tabs never stream at once.
The holder keeps it by sending input or heartbeats; silent for ``timeout_s`` it lapses, and
anyone may claim it. STOP never needs the lease (the server does not ask).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Holder:
    operator_id: str  # the session's identity (access.Operator), shown to the others
    page_id: int  # which of that session's pages

    @property
    def label(self) -> str:
        return f"{self.operator_id} (page {self.page_id})"


class ControlLease:
    def __init__(self, *, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if timeout_s <= 0:
            raise ValueError("the lease timeout must be positive")
        self.timeout_s, self._clock = timeout_s, clock
        self.holder: Holder | None = None
        self._seen_s = -float("inf")  # the holder's last input or heartbeat
        self.since_s = 0.0

    def claim(self, who: Holder) -> str | None:
        """Take or keep the lease for ``who`` (its input counts as a heartbeat); the reason if
        another page holds it and is not silent."""
        now = self._clock()
        if self.holder is not None and self.holder != who and now - self._seen_s <= self.timeout_s:
            return (f"control is held by {self.holder.label} (for {now - self.since_s:.0f} s); you are watching: "
                    f"take over once they release it or go silent for {self.timeout_s:g} s")
        if self.holder != who:
            self.holder, self.since_s = who, now
        self._seen_s = now
        return None

    def touch(self, who: Holder) -> bool:
        """A heartbeat: keeps the lease if ``who`` holds it (never takes it)."""
        if self.holder != who or self.expired():
            return False
        self._seen_s = self._clock()
        return True

    def release(self, who: Holder) -> bool:
        if self.holder != who:
            return False
        self.holder = None
        return True

    def expired(self) -> bool:
        return self.holder is not None and self._clock() - self._seen_s > self.timeout_s

    def expire(self) -> Holder | None:
        """Drop a silent holder; returns it (its motion must be stopped), else None."""
        if not self.expired():
            return None
        lapsed, self.holder = self.holder, None
        return lapsed

    def status(self, who: Holder) -> dict[str, object]:
        """What a page shows: who holds control, whether it is this page."""
        holder = None if self.expired() else self.holder
        return {"holder": holder.label if holder else None, "mine": holder == who,
                "held_s": round(self._clock() - self.since_s, 1) if holder else None,
                "timeout_s": self.timeout_s}
