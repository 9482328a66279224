"""The chaos harness's parts (issue 17): seeded faults, and the injection on real processes.
The runs themselves (minutes each) are `python -m local_site.chaos`, reported, not in CI."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from common.node import wait_for
from local_site.chaos import FAULTS, TARGETS, Fault, inject
from local_site.soak import services_of


def test_a_seed_draws_the_same_fault_and_seeds_cover_every_kind() -> None:
    assert Fault.draw(7, "weld-path", 60.0) == Fault.draw(7, "weld-path", 60.0)
    faults = [Fault.draw(s, "weld-path", 60.0) for s in range(20)]
    assert {f.kind for f in faults} == set(FAULTS)
    for f in faults:
        assert 3.0 <= f.at_s <= 60.0 and 1.0 <= f.hold_s <= 5.0
        assert f.target == "link" if f.kind == "cut" else f.target in TARGETS["weld-path"]


def _state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


@pytest.fixture
def service() -> subprocess.Popen:
    """A stand-in service: a child of this process named as the supervisor names them."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "--name", "victim"])
    yield proc
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def test_sigstop_freezes_the_named_service_for_its_hold_then_it_runs_on(service: subprocess.Popen) -> None:
    sites = SimpleNamespace(local=SimpleNamespace(pid=os.getpid()), remote=None, proxy=None)
    assert wait_for(lambda: services_of({"local": os.getpid()}).get("local/victim") == service.pid, 5.0)
    t0 = time.monotonic()
    said = inject(Fault(kind="sigstop", target="local/victim", at_s=0.0, hold_s=1.0), sites)
    assert time.monotonic() - t0 >= 1.0 and "SIGSTOPped" in said
    assert _state(service.pid) in "SR"  # continued


def test_sigkill_kills_the_named_service(service: subprocess.Popen) -> None:
    sites = SimpleNamespace(local=SimpleNamespace(pid=os.getpid()), remote=None, proxy=None)
    assert wait_for(lambda: services_of({"local": os.getpid()}).get("local/victim") == service.pid, 5.0)
    assert "SIGKILLed" in inject(Fault(kind="sigkill", target="local/victim", at_s=0.0, hold_s=1.0), sites)
    assert service.wait(5.0) == -signal.SIGKILL
    assert "not running" in inject(Fault(kind="sigkill", target="local/absent", at_s=0.0, hold_s=1.0), sites)
