import os

# Offscreen MuJoCo rendering on CPU-only machines; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest


@pytest.fixture(scope="module", autouse=True)
def _module_user_data_dir(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Each test module, and each test (below), its own user data directory, inherited by the
    sites it starts: the journals a site keeps by default (issue 17) and the teaching files
    never pass from one test to the next, nor from or to the user's own. Module-wide too, for
    the sites a module-scoped fixture starts (autouse fixtures come first in their scope)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("XDG_DATA_HOME", str(tmp_path_factory.mktemp("xdg")))
        yield


@pytest.fixture(autouse=True)
def _own_user_data_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path_factory.mktemp("xdg")))
