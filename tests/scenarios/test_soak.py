"""The soak (``farside bench --soak``), short: both sites under the mixed load for under a
minute, every service measured at the start and the end, and nothing grows without bound."""

from __future__ import annotations

import math


from local_site.soak import soak


def test_a_short_soak_measures_every_service_and_memory_stays_bounded() -> None:
    result = soak(duration_s=30.0, interval_s=10.0)
    services = result["services"]
    assert {"local/teaching", "local/monitor", "remote/driver", "remote/camera_main"} <= set(services), sorted(services)
    assert result["load"]["edits_ok"] >= 5, result["load"]
    for name, s in services.items():
        assert s["rss_mb_end"] is not None and not s["restarted"], (name, s)
        # Bounded, not a speed target: a leak of the soak's own load (edits, plans, frames)
        # would show as steady growth; a Python process settles within tens of MB.
        assert s["rss_mb_end"] <= 1.25 * s["rss_mb_baseline"] + 20.0, (name, s)
        assert s["cpu_s_end"] >= s["cpu_s_start"]
    assert len(result["intervals"]) >= 3
    latencies = [i.get("color_latency_p50_ms") for i in result["intervals"]]
    assert any(v is not None and math.isfinite(v) for v in latencies), result["intervals"]
