"""The simulated world of the remote site: the scene file and how to load it."""

from __future__ import annotations

from pathlib import Path

import mujoco

SCENE_MJCF = Path(__file__).resolve().parent / "world" / "scene.xml"


def load_scene(path: Path = SCENE_MJCF) -> mujoco.MjModel:
    """The scene model (robot included from common/robot/youbot.xml)."""
    return mujoco.MjModel.from_xml_path(str(path))
