"""The layout a launcher sends once: every stream where one would look for it.

Left: the 3D scene (the base on the floor, the robot's links, the cameras with their
frusta once registered, the point cloud, taught / planned / executed paths, registration
markers, the map and the base route) over the link-health time series. Right: per camera
colour and depth, the AR preview, and the registration residuals, robot state and log.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from common.rerun import entities as ent


def farside_blueprint(cameras: tuple[str, ...]) -> rrb.Blueprint:
    images = [
        rrb.Horizontal(
            rrb.Spatial2DView(origin=ent.camera_color(cam), name=f"{cam}: colour"),
            rrb.Spatial2DView(origin=ent.camera_depth(cam), name=f"{cam}: depth"),
            rrb.Spatial2DView(origin=ent.preview(cam), name=f"{cam}: AR preview"),
        )
        for cam in cameras
    ]
    health = rrb.Tabs(
        rrb.TimeSeriesView(origin=ent.stat("camera"), name="frames: latency, fps, loss"),
        rrb.TimeSeriesView(origin=ent.stat("link"), name="link: state, impairment"),
        rrb.TimeSeriesView(origin=ent.stat("command"), name="command round trip"),
        name="health",
    )
    details = rrb.Tabs(
        *[
            rrb.BarChartView(origin=ent.stat("registration", cam, "residual_mm"), name=f"{cam}: registration residuals")
            for cam in cameras
        ],
        rrb.TimeSeriesView(origin=ent.stat("registration"), name="registration rms"),
        rrb.TimeSeriesView(origin=ent.stat("arm"), name="arm joints"),
        rrb.TimeSeriesView(origin=ent.stat("base"), name="base pose"),
        rrb.TextLogView(origin="log", name="log"),
        name="details",
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin=ent.WORLD, name="robot, cameras, paths"), health, row_shares=[3, 2]),
            rrb.Vertical(*images, details, row_shares=[1] * len(images) + [1]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=False,
    )
