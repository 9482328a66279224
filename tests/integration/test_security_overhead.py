"""What TLS costs on the link between the sites: request round trip and frame latency.

The same two-router topology as ``farside remote`` / ``farside local`` (a robot-side
client of the remote router, an operator-side client of the local router), once over
plain TCP and once over TLS with mutual authentication and the remote ACL, alternating:

    python -m tests.integration.test_security_overhead [--rounds 3] [--requests 500] [--seconds 5]

The test only checks that both links carry the traffic; the numbers are for the README.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.keys import Keys
from common.messages import ColorFrame, JointTrajectory, Reply, decode, encode
from common.processes import free_port
from common.security.certs import CertDir, make_certs
from common.security.site import router_settings
from common.zenoh_session import ZenohConfig, open_session

KEYS = Keys()
FRAME_BYTES = 200_000  # about one 640x480 JPEG + depth PNG of the main camera
FRAME_HZ = 30.0


def _percentiles(samples_ms: list[float]) -> dict[str, float]:
    if not samples_ms:
        return {"n": 0}
    a = np.asarray(samples_ms)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3), "n": len(a)}


def measure(certs: CertDir | None, *, requests: int, seconds: float) -> dict[str, Any]:
    """Round trips of program-sized requests and one-way latency of frame-sized messages."""
    port = free_port()
    link = f"{'tls' if certs else 'tcp'}/127.0.0.1:{port}"
    in_site, local_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    remote_extra = router_settings("remote", certs, KEYS) if certs else {}
    local_extra = router_settings("local", certs, KEYS) if certs else {}
    with (
        open_session(ZenohConfig(mode="router", listen=(link, in_site), extra=remote_extra)),
        open_session(ZenohConfig(mode="client", connect=(in_site,))) as robot,
        open_session(ZenohConfig(mode="router", listen=(local_ep,), connect=(link,), extra=local_extra)),
        open_session(ZenohConfig(mode="client", connect=(local_ep,))) as operator,
    ):
        robot.declare_queryable(
            KEYS.arm_program, lambda q: q.reply(q.key_expr, encode(Reply(ok=True, reason="accepted")))
        )
        latencies: list[float] = []
        operator.declare_subscriber(
            KEYS.camera_color("main"),
            lambda s: latencies.append((time.time_ns() - decode(s.payload.to_bytes(), ColorFrame).capture_ns) / 1e6),
        )
        program = encode(
            JointTrajectory(program_id="bench", time_from_start_s=np.arange(1.0, 11.0), position_rad=np.zeros((10, 5)))
        )
        deadline = time.monotonic() + 10.0
        while not list(operator.get(KEYS.arm_program, payload=program, timeout=1.0)) and time.monotonic() < deadline:
            time.sleep(0.05)  # the routers are still exchanging declarations
        rtts: list[float] = []
        for _ in range(requests):
            t0 = time.perf_counter()
            replies = list(operator.get(KEYS.arm_program, payload=program, timeout=5.0))
            if replies and replies[0].ok is not None:
                rtts.append((time.perf_counter() - t0) * 1e3)
        stop = threading.Event()
        publisher = robot.declare_publisher(KEYS.camera_color("main"), congestion_control=zenoh.CongestionControl.DROP)
        jpeg = np.random.default_rng(0).integers(0, 256, FRAME_BYTES, dtype=np.uint8).tobytes()  # incompressible

        def frames() -> None:
            i = 0
            while not stop.wait(1.0 / FRAME_HZ):
                i += 1
                publisher.put(
                    encode(
                        ColorFrame(camera="main", frame_index=i, sim_time_s=0.0, capture_ns=time.time_ns(), jpeg=jpeg)
                    )
                )

        sender = threading.Thread(target=frames, daemon=True)
        sender.start()
        time.sleep(seconds)
        stop.set()
        sender.join()
        time.sleep(0.2)
        publisher.undeclare()
    return {
        "link": link.split("/")[0],
        "round_trip_ms": _percentiles(rtts),
        "frame_latency_ms": _percentiles(latencies),
        "frames_sent_hz": FRAME_HZ,
        "frame_bytes": FRAME_BYTES,
    }


def test_tls_and_plain_links_both_carry_requests_and_frames(tmp_path: Path) -> None:
    certs = make_certs(tmp_path / "certs")
    for c in (None, certs):
        result = measure(c, requests=20, seconds=2.0)
        assert result["round_trip_ms"]["n"] == 20, result
        assert result["frame_latency_ms"]["n"] >= 5, result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="TLS overhead on the link between the sites")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--requests", type=int, default=500)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        certs = make_certs(Path(tmp))
        runs = [
            measure(c, requests=args.requests, seconds=args.seconds) for _ in range(args.rounds) for c in (None, certs)
        ]  # alternating: load drifts hit both alike
    print(json.dumps(runs, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
