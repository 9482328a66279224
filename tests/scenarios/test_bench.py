"""`farside bench` runs the sites over a profile and reports its table and JSON."""

from __future__ import annotations

import json
import subprocess


from tests.sites import farside


def test_bench_over_a_delayed_link_reports_every_figure_on_both_links(tmp_path):
    report = tmp_path / "bench.json"
    out = subprocess.run(
        farside(
            "bench",
            "--impair",
            "latency=20ms",
            "--link",
            "tcp",
            "--link",
            "udp",
            "--duration",
            "5",
            "--report",
            str(report),
        ),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "latency=20ms" in out.stdout and "once" in out.stdout  # the table
    results = json.loads(report.read_text())
    assert [r["link"] for r in results] == ["tcp", "udp"]  # side by side
    for result in results:
        assert result["programs"]["submitted"] > 0
        assert (
            result["programs"]["executed"] == result["programs"]["submitted"]
            and result["programs"]["executed_twice"] == 0
        )
        assert result["fps"] > 0 and result["camera_mbit_s"] > 1.0  # frames really cross the link
        assert result["command_rtt_ms"]["p50"] >= 38.0  # two crossings of a 20 ms link
        assert "safe_stop_error" not in result and result["safe_stop_attempts"] >= 1
        assert 0 < result["safe_stop_ms"] < 1000 and result["reconnect_s"] < 5
        assert 15.0 < result["realised"]["to_local"]["delay_ms"]["p50"] < 30.0


def test_bench_refuses_a_bad_profile_before_starting_anything():
    out = subprocess.run(farside("bench", "--impair", "latency=fast"), capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "latency" in out.stderr
