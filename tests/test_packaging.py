"""An installed farside (a wheel, not the editable source tree) carries everything it reads."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from common.paths import DEPLOY_DIR

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    out = tmp_path_factory.mktemp("wheel")
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(out),
                            str(ROOT)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-2000:]
    return zipfile.ZipFile(next(out.glob("farside-*.whl")))


def test_the_wheel_ships_the_site_files_where_the_code_looks_for_them(wheel: zipfile.ZipFile) -> None:
    names = set(wheel.namelist())
    shipped = {p.relative_to(ROOT).as_posix() for p in DEPLOY_DIR.rglob("*") if p.is_file()}
    assert shipped and shipped <= names, sorted(shipped - names)  # beside common/, as common.paths expects


def test_the_wheel_ships_the_robot_the_worlds_and_the_console_page(wheel: zipfile.ZipFile) -> None:
    names = set(wheel.namelist())
    for needed in ("common/robot", "remote_site/world", "local_site/console/static"):
        assert any(n.startswith(needed + "/") for n in names), needed
