"""`farside demo` end to end: both sites, the scripted check, the JSON report."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.sites import farside


SEEDS = (0, 1)


@pytest.mark.parametrize("seed", SEEDS)
def test_demo_passes_its_scripted_check_and_reports(tmp_path, seed):
    report_path = tmp_path / "report.json"
    out = subprocess.run(
        farside("demo", "--rerun", "off", "--duration", "20", "--seed", str(seed), "--report", str(report_path)),
        capture_output=True,
        text=True,
        timeout=240,
    )
    report = json.loads(report_path.read_text())
    failed = {k: v for k, v in report.get("steps", {}).items() if not v["ok"]}
    assert out.returncode == 0 and report["success"], (failed, out.stderr[-3000:])
    assert set(report["services"]["remote"]) >= {"driver", "base", "camera_main"}
    assert "monitor" in report["services"]["local"]
    main = report["cameras"]["main"]
    assert main["frames"] > 0 and main["fps"] > 0
    assert main["latency_ms"]["p50"] > 0 and main["latency_ms"]["p99"] >= main["latency_ms"]["p50"]
    assert report["arm_state_hz"] > 0
    assert report["command_rtt_ms"]["n"] > 0
    assert 0 < report["realtime_factor"] <= 1.05
    assert report["seed"] == seed


def test_weld_path_scenario_runs_the_teaching_workflow_and_scores_it(tmp_path):
    report_path = tmp_path / "weld.json"
    out = subprocess.run(
        farside(
            "demo",
            "--rerun",
            "off",
            "--scenario",
            "weld-path",
            "--duration",
            "5",
            "--seed",
            "3",
            "--report",
            str(report_path),
        ),
        capture_output=True,
        text=True,
        timeout=400,
    )
    report = json.loads(report_path.read_text())
    assert out.returncode == 0 and report["success"], (report.get("steps"), out.stderr[-3000:])
    reg = report["registration"]["main"]
    assert reg["translation_error_mm"] < 5 and reg["rotation_error_deg"] < 0.5  # the benchmark targets are tighter
    for key in ("point_error_mm", "plane_error_mm"):
        assert 0 <= report["teaching"][key]["mean"] <= report["teaching"][key]["max"]
    assert report["execution"]["path_deviation_mm"]["max"] < 10
    assert set(report["durations_s"]) >= {
        "registration",
        "position_teaching",
        "attitude_teaching",
        "simulation",
        "execution",
    }


def test_demo_over_an_impaired_link_still_passes_and_reports_the_realised_impairment(tmp_path):
    report_path = tmp_path / "impaired.json"
    out = subprocess.run(
        farside(
            "demo",
            "--rerun",
            "off",
            "--duration",
            "20",
            "--impair",
            "latency=20ms,jitter=2ms",
            "--report",
            str(report_path),
        ),
        capture_output=True,
        text=True,
        timeout=240,
    )
    report = json.loads(report_path.read_text())
    failed = {k: v for k, v in report.get("steps", {}).items() if not v["ok"]}
    assert out.returncode == 0 and report["success"], (failed, out.stderr[-3000:])
    realised = report["impairment"]["realised"]
    assert "latency=20ms" in report["impairment"]["profile"]
    text = json.dumps(realised)
    assert "p50" in text  # the proxy's measured delay distribution is in the report
    # the program round trip crosses the link twice: it cannot be faster than 2 x 20 ms
    assert report["command_rtt_ms"]["p50"] >= 38.0
