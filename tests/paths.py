"""Where the repository is, for tests that read its files (site files, scripts, docs): one
answer, whatever folder a test lives in."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
