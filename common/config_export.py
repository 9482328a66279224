"""`farside config export DIR`: the shipped site files, Zenoh router configs, impairment
profiles and systemd units, written out for a user to edit (then `--config DIR/...`)."""

from __future__ import annotations

import shutil
from pathlib import Path

from common.paths import DEPLOY_DIR


def shipped_files() -> list[Path]:
    """Every file farside reads from ``deploy/`` (relative paths; docs and caches left out)."""
    return sorted(
        p.relative_to(DEPLOY_DIR)
        for p in DEPLOY_DIR.rglob("*")
        if p.is_file() and p.suffix != ".md" and "__pycache__" not in p.parts
    )


def export_config(dest: Path, *, force: bool = False) -> list[Path]:
    """Copy the shipped files into ``dest``; refuses (changing nothing) to replace a file
    there unless ``force``. Returns the files written."""
    files = shipped_files()
    existing = [dest / f for f in files if (dest / f).exists()]
    if existing and not force:
        raise FileExistsError(
            f"{len(existing)} file(s) already in {dest} (e.g. {existing[0]}): pass --force to replace them"
        )
    written = []
    for f in files:
        target = dest / f
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(DEPLOY_DIR / f, target)
        written.append(target)
    return written
