"""Ports for the launchers: the usual one when it is free, another when it is taken."""

from __future__ import annotations

import socket

from common.processes import free_port, port_or_free


def test_a_free_port_is_kept_and_a_taken_one_replaced() -> None:
    port = free_port()
    assert port_or_free(port) == port
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        other = port_or_free(busy)
        assert other != busy and 0 < other < 65536
