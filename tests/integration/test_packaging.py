"""An installed farside (a wheel, not the editable source tree) carries everything it reads."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from common.paths import DEPLOY_DIR
from common.supervisor import load_site
from tests.paths import REPO_ROOT

ROOT = REPO_ROOT


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    out = tmp_path_factory.mktemp("wheel")
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(out), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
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


def test_config_export_writes_the_shipped_files_out_and_refuses_to_replace_them(tmp_path: Path) -> None:
    dest = tmp_path / "etc-farside"
    out = subprocess.run(
        [sys.executable, "-m", "common.cli", "config", "export", str(dest)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    for name in (
        "remote_site.toml",
        "local_site.toml",
        "zenoh/remote_router.json5",
        "systemd/farside-remote.service",
        "impairment_profiles.toml",
    ):
        assert (dest / name).read_bytes() == (DEPLOY_DIR / name).read_bytes(), name
    assert load_site(dest / "remote_site.toml").services  # an exported site file is a site file
    (dest / "remote_site.toml").write_text("# the user's edit\n")
    again = subprocess.run(
        [sys.executable, "-m", "common.cli", "config", "export", str(dest)], capture_output=True, text=True, timeout=60
    )
    assert again.returncode == 2 and "--force" in again.stderr and "Traceback" not in again.stderr
    assert (dest / "remote_site.toml").read_text() == "# the user's edit\n"  # nothing replaced
