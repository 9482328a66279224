"""Ctrl-C and SIGTERM as a stop event, safely.

A Python signal handler runs in the main thread between two bytecodes, possibly while
that thread holds the very lock an ``Event.set`` needs (a second SIGTERM arriving during
the first handler deadlocked a service this way). So the handler does nothing; the C-level
wakeup fd carries the signal to a watcher thread, which sets the event.
"""

from __future__ import annotations

import logging
import os
import signal
import threading

log = logging.getLogger("farside")


def stop_on_signals(name: str = "farside") -> threading.Event:
    """An event set by the first SIGINT or SIGTERM (later ones are absorbed)."""
    stop = threading.Event()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: None)  # keeps the default action (death) away; no locks

    def watch() -> None:
        signum = os.read(read_fd, 1)[0]
        log.info("%s: %s received, stopping", name, signal.Signals(signum).name)
        stop.set()

    threading.Thread(target=watch, name="signals", daemon=True).start()
    return stop
