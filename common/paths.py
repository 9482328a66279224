"""Where farside keeps what it writes for a user: one place, so every service agrees."""

from __future__ import annotations

import os
from pathlib import Path


def user_data_dir() -> Path:
    """``$XDG_DATA_HOME/farside`` (default ``~/.local/share/farside``): never the launch
    directory, so a file name from a request cannot reach the user's own files there."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "farside"
