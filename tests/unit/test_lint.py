"""The code lints clean (ruff, with the rules in pyproject.toml): no unused or undefined
names, no syntax errors, and every file as `ruff format` writes it. Part of the suite, so the
README's test command runs it."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from tests.paths import REPO_ROOT

ROOT = REPO_ROOT


def _ruff() -> str:
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    assert ruff, "ruff is a test dependency (pip install -e '.[test]')"
    return ruff


def test_ruff_finds_nothing() -> None:
    ruff = _ruff()
    out = subprocess.run(
        [ruff, "check", "--output-format", "concise", str(ROOT)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


def test_every_file_is_formatted() -> None:
    """`ruff format` leaves every file as it is: run it on the files this names."""
    out = subprocess.run(
        [_ruff(), "format", "--check", str(ROOT)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
