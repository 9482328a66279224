"""An installed farside (a wheel, not the editable source tree) carries everything it reads."""

from __future__ import annotations

import os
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


def test_a_wheel_in_a_fresh_venv_runs_the_demo_from_any_directory(wheel: zipfile.ZipFile, tmp_path: Path) -> None:
    """The wheel, not the source tree: installed into a new venv and run from a directory
    that has nothing of farside in it. Its dependencies come from this environment (a .pth
    naming our site-packages, and our .pth files but the editable install's), so farside
    itself can come only from the wheel, and the test needs no download."""
    venv, elsewhere = tmp_path / "venv", tmp_path / "elsewhere"
    elsewhere.mkdir()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    installed = subprocess.run(
        [python, "-m", "pip", "install", "--no-deps", "--no-index", wheel.filename],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert installed.returncode == 0, installed.stderr[-2000:]
    purelib = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    ours = subprocess.run(
        [sys.executable, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # First in name order, so that the .pth files copied from ours (Pinocchio's cmeel.pth,
    # which imports a module of ours) find our directory already on sys.path.
    (Path(purelib) / "_farside_test_dependencies.pth").write_text(ours + "\n")
    for pth in Path(ours).glob("*.pth"):
        if not pth.name.startswith("__editable__") and not (Path(purelib) / pth.name).exists():
            (Path(purelib) / pth.name).write_text(pth.read_text())
    where = subprocess.run(
        [python, "-c", "import common.paths, local_site, remote_site; print(common.paths.DEPLOY_DIR)"],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        timeout=60,
    )
    assert where.returncode == 0, where.stderr[-2000:]
    assert where.stdout.strip().startswith(purelib), f"farside came from {where.stdout.strip()}, not the wheel"
    demo = subprocess.run(
        [venv / "bin" / "farside", "demo", "--duration", "15"],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        timeout=300,
        env={**os.environ, "TMPDIR": str(tmp_path), "PATH": f"{venv / 'bin'}:/usr/bin:/bin"},
    )
    assert demo.returncode == 0, demo.stdout[-3000:] + demo.stderr[-3000:]
    assert "cannot read site file" not in demo.stderr
