"""Where farside finds its site files and keeps what it writes for a user: one place each,
so every service agrees."""

from __future__ import annotations

import os
from pathlib import Path


def user_data_dir() -> Path:
    """``$XDG_DATA_HOME/farside`` (default ``~/.local/share/farside``): never the launch
    directory, so a file name from a request cannot reach the user's own files there."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "farside"


# The site files, Zenoh and impairment settings: beside the packages, in a source tree and
# in an installed one alike (pyproject ships deploy/ as package data).
DEPLOY_DIR = Path(__file__).resolve().parent.parent / "deploy"
