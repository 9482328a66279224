"""The bench's table never leaves a figure out in silence (issue 12)."""

from __future__ import annotations

import math

from local_site.bench import table

NAN = math.nan


def _stream(fps: float, p50: float) -> dict[str, float]:
    return {
        "fps": fps,
        "latency_p50_ms": p50,
        "latency_p99_ms": p50,
        "arrived_fps": 0.4,
        "mbit_s": 0.8,
        "queue_delay_ms": 2900.0,
    }


def _result(depth_fps: float) -> dict:
    return {
        "profile": "lossy",
        "link": "udp",
        "frames_latency_ms": {"p50": NAN, "p95": NAN, "p99": NAN},
        "fps": depth_fps,
        "frames_skipped": 0,
        "camera_mbit_s": 1.6,
        "command_rtt_ms": {"p50": 65.0, "p99": 136.0},
        "programs": {"submitted": 21, "executed": 21, "executed_twice": 0, "aborted": {}},
        "safe_stop_ms": 168.6,
        "safe_stop_attempts": 1,
        "reconnect_s": 0.34,
        "streams": {"color": _stream(25.7, 60.0), "depth": _stream(depth_fps, NAN if not depth_fps else 90.0)},
    }


def test_a_stream_with_no_decoded_frame_says_why_its_latency_is_missing() -> None:
    lines = table([_result(depth_fps=0.0)]).splitlines()
    assert lines[-1].startswith("lossy over udp: no RGB-D pair decoded, so no latency figure")
    assert "depth arriving at 0.4 frames/s" in lines[-1]
    assert not any("no RGB-D pair" in line for line in table([_result(depth_fps=5.0)]).splitlines())
