"""A Node's close undeclares what another thread is still using once that thread lets go."""

from __future__ import annotations

import zenoh

from common.node import _undeclare


class Busy:
    """A declaration the binding refuses while another thread holds it, ``busy`` times."""

    def __init__(self, busy: int, error: Exception | None = None) -> None:
        self.busy, self.error, self.calls, self.undeclared = busy, error, 0, False

    def undeclare(self) -> None:
        self.calls += 1
        if self.error is not None:
            raise self.error
        if self.calls <= self.busy:
            raise RuntimeError("Already borrowed")
        self.undeclared = True


def test_a_declaration_in_use_is_undeclared_once_it_is_free() -> None:
    item = Busy(busy=2)
    _undeclare(item)
    assert item.undeclared and item.calls == 3


def test_one_that_stays_busy_or_is_gone_is_left_without_raising() -> None:
    stuck = Busy(busy=100)
    _undeclare(stuck, attempts=3)
    assert not stuck.undeclared and stuck.calls == 3
    gone = Busy(busy=0, error=zenoh.ZError("session closed"))
    _undeclare(gone)
    assert gone.calls == 1
