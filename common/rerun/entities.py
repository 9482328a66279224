"""Entity paths of the farside recording, in one place (the blueprint and the loggers share them).

Spatial data lives under ``world`` so transforms compose: the base on the floor (odometry),
the robot's links under it, each camera under ``world/camera/<cam>`` (its pose once
registered) with colour and depth each under its own pinhole. Time series mirror the Zenoh keys under
``stats``.
"""

from __future__ import annotations

WORLD = "world"
BASE = "world/base"  # Transform3D from odometry: the base frame on the floor
ROBOT = "world/base/robot"  # one child per visual geom of common/robot/youbot.xml
TAUGHT = "world/base/teach/taught"
PLANNED = "world/base/teach/planned"
EXECUTED = "world/base/teach/executed"
MAP = "world/map"  # mobile manipulation: occupancy grid, stand point, base route (odometry frame)
OCCUPANCY = "world/map/occupancy"
STAND_POINT = "world/map/stand_point"
ROUTE = "world/map/route"
STATS = "stats"
PREVIEW = "preview"


def camera(cam: str) -> str:
    """world_from_camera (from the registration) and the Pinhole."""
    return f"world/camera/{cam}"


def camera_color(cam: str) -> str:
    """Pinhole + colour image (projected into 3D under the camera's pose)."""
    return f"world/camera/{cam}/color"


def camera_depth(cam: str) -> str:
    """Pinhole of the downsampled grid + depth image."""
    return f"world/camera/{cam}/depth"


def point_cloud(cam: str) -> str:
    return f"world/base/points/{cam}"


def markers(cam: str) -> str:
    return f"world/base/registration/{cam}"


def preview(cam: str) -> str:
    return f"{PREVIEW}/{cam}"


def stat(*parts: str) -> str:
    return "/".join((STATS, *(p for p in parts if p)))
