"""The control lease: one client at a time may move the robot; the others watch.

Pure rules with an injected clock, so they are tested without a network. The same rules
run in two places: the console (which of its pages may send, local_site/console/lease.py)
and the robot's driver (which client's commands the remote site obeys; the base follows
the driver's ``ControlState``). A holder keeps the lease by renewing it (input, heartbeats,
renew requests); silent for ``timeout_s`` it lapses and anyone may claim it. STOP never
needs the lease.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable
from typing import Generic, Protocol, TypeVar


class Labelled(Hashable, Protocol):
    @property
    def label(self) -> str: ...


H = TypeVar("H", bound=Labelled)


class ControlLease(Generic[H]):
    def __init__(self, *, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if timeout_s <= 0:
            raise ValueError("the lease timeout must be positive")
        self.timeout_s, self._clock = timeout_s, clock
        self.holder: H | None = None
        self._seen_s = -float("inf")  # the holder's last input or heartbeat
        self.since_s = 0.0

    def claim(self, who: H) -> str | None:
        """Take or keep the lease for ``who`` (its input counts as a heartbeat); the reason if
        another holder has it and is not silent."""
        now = self._clock()
        if self.holder is not None and self.holder != who and now - self._seen_s <= self.timeout_s:
            return (
                f"control is held by {self.holder.label} (for {now - self.since_s:.0f} s); you are watching: "
                f"take over once they release it or go silent for {self.timeout_s:g} s"
            )
        if self.holder != who:
            self.holder, self.since_s = who, now
        self._seen_s = now
        return None

    def touch(self, who: H) -> bool:
        """A heartbeat: keeps the lease if ``who`` holds it (never takes it)."""
        if self.holder != who or self.expired():
            return False
        self._seen_s = self._clock()
        return True

    def release(self, who: H) -> bool:
        if self.holder != who:
            return False
        self.holder = None
        return True

    def expired(self) -> bool:
        return self.holder is not None and self._clock() - self._seen_s > self.timeout_s

    def expire(self) -> H | None:
        """Drop a silent holder; returns it (its motion must be stopped), else None."""
        if not self.expired():
            return None
        lapsed, self.holder = self.holder, None
        return lapsed

    def current(self) -> H | None:
        """The holder, or None if the lease is free or lapsed."""
        return None if self.expired() else self.holder

    def held_s(self) -> float:
        return self._clock() - self.since_s


def command_refusal(holder: str, sender: str) -> str | None:
    """Why the robot refuses a motion command from ``sender`` while ``holder`` holds control
    ("" = free: any authorised client may command, e.g. the planner and scripts that never
    claim), or None if it is obeyed."""
    if not holder or sender == holder:
        return None
    who = f"{sender!r}" if sender else "a client that did not claim control"
    return f"control is held by {holder!r}: motion commands from {who} are refused (STOP is always accepted)"


class Named(str):
    """A holder known by the name it claims under (the robot's lease): a ``str`` with a label."""

    @property
    def label(self) -> str:
        return str(self)
