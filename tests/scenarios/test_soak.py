"""The soak (``farside bench --soak``), short: both sites under the mixed load (streaming,
edits, plans, a program run on the arm, a Rerun recording) for under a minute, every service
measured at the start and the end, nothing grows without bound, and the report carries what
the hour-long run is judged on."""

from __future__ import annotations

import math

from local_site.soak import soak


def test_a_short_soak_measures_every_service_and_memory_stays_bounded() -> None:
    result = soak(duration_s=40.0, interval_s=10.0, execute_period_s=15.0)
    services = result["services"]
    assert {"local/teaching", "local/monitor", "remote/driver", "remote/camera_main"} <= set(services), sorted(services)
    load = result["load"]
    assert load["edits_ok"] >= 5 and load["executes_ok"] >= 1, load  # the taught path ran on the arm
    for name, s in services.items():
        assert s["rss_mb_end"] is not None and not s["restarted"], (name, s)
        # Bounded, not a speed target: a leak of the soak's own load (edits, plans, frames)
        # would show as steady growth; a Python process settles within tens of MB.
        assert s["rss_mb_end"] <= 1.25 * s["rss_mb_baseline"] + 20.0, (name, s)
        assert s["cpu_s_end"] >= s["cpu_s_start"]
    intervals = result["intervals"]
    assert len(intervals) >= 3
    latencies = [i.get("color_latency_p50_ms") for i in intervals]
    assert any(v is not None and math.isfinite(v) for v in latencies), intervals
    for key in ("color_queue_delay_ms", "color_in_flight", "dropped_before_encode", "rgbd_skipped", "refused_messages"):
        assert any(i.get(key) is not None for i in intervals), (key, intervals)
    assert intervals[-1]["rerun_mb"] > intervals[0]["rerun_mb"] > 0.0  # every service records into it
    verdict = result["verdict"]
    assert {"rss_within_10pct", "no_queue_growing", "latency_p50_within_20pct"} <= set(verdict)
    assert verdict["pass"] == all(verdict[k]["ok"] for k in verdict if k != "pass")
