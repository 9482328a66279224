import os

# Offscreen MuJoCo rendering on CPU-only machines; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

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


# The layer a test lives in says what it needs: tests/unit/ runs in this process alone;
# tests/integration/ starts real Zenoh sessions or processes; tests/scenarios/ runs whole
# workflows of both sites. The folder applies the marker, so `-m "not integration"` is the
# fast unit layer and no file has to remember to mark itself.
_LAYER_MARKS = {"integration": ("integration",), "scenarios": ("integration", "scenario")}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    tests_dir = Path(__file__).resolve().parent
    for item in items:
        try:
            layer = Path(item.path).resolve().relative_to(tests_dir).parts[0]
        except ValueError:
            continue
        for mark in _LAYER_MARKS.get(layer, ()):
            item.add_marker(mark)
