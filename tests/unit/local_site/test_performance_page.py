"""The bench's block on the performance page: newest first, with its command and load."""

from __future__ import annotations

from pathlib import Path

from local_site.performance_page import bench_markdown, prepend_block

RESULT = {
    "profile": "lte",
    "link": "udp",
    "streams": {"color": {"fps": 28.6, "latency_p50_ms": 73.2}, "depth": {"fps": 5.1, "latency_p50_ms": 120.0}},
    "command_rtt_ms": {"p50": 79.0, "p99": 146.0},
    "programs": {"executed": 41, "submitted": 41},
    "safe_stop_ms": 205.0,
}


def test_a_new_block_goes_first_and_keeps_what_was_there(tmp_path: Path) -> None:
    page = tmp_path / "PERFORMANCE.md"
    page.write_text("# Measured performance\n\nIntro.\n\n## 2026-12-16, evening\n\nold figures\n")
    prepend_block(page, ["--impair", "lte", "--performance", "x"], bench_markdown([RESULT]), "1.0 / 1.0 / 1.0")
    text = page.read_text()
    assert text.startswith("# Measured performance\n\nIntro.\n\n## ")
    assert text.index("| lte | udp | 28.6 / 73 | 5.1 / 120 | 79.0 / 146.0 | 41 / 41 | 205.0 |") < text.index(
        "old figures"
    )
    assert "`farside bench --impair lte`" in text and "before: 1.0 / 1.0 / 1.0; after: " in text


def test_a_failed_profile_is_a_row_with_its_reason() -> None:
    assert "| satellite | tcp | sites did not start |" in bench_markdown(
        [{"profile": "satellite", "link": "tcp", "error": "sites did not start"}]
    )
