"""The simulated world of the remote site: the scene file and how to load it."""

from __future__ import annotations

from pathlib import Path

import mujoco

SCENE_MJCF = Path(__file__).resolve().parent / "world" / "scene.xml"
MARKER_GEOM = "marker_sphere"
MARKER_SUBDIVISIONS = 4  # icosphere: facets within ~0.01 mm of the true surface


def load_scene(path: Path = SCENE_MJCF, *, world: str = "") -> mujoco.MjModel:
    """The scene model (robot included from common/robot/youbot.xml); ``world`` names a
    generated scenario world (``remote_site.scenario_world``, e.g. ``pick-place:easy:3:7``)
    built from this scene, "" for the scene as it is.

    The blue registration marker is rendered as a finely subdivided icosphere: MuJoCo draws
    a sphere geom with facets about 0.1 mm inside its true surface, a bias the depth-based
    marker fit would inherit. The shared robot file keeps a plain sphere (Pinocchio reads
    it too and has no builtin meshes); only the simulator's copy is refined, with the same
    centre and radius, and it never collides.
    """
    spec = mujoco.MjSpec.from_file(str(path))
    marker = spec.geom(MARKER_GEOM)
    if marker is not None:
        mesh = spec.add_mesh(name=f"{MARKER_GEOM}_mesh")
        mesh.make_sphere(MARKER_SUBDIVISIONS)
        mesh.scale = [marker.size[0]] * 3
        marker.type, marker.meshname = mujoco.mjtGeom.mjGEOM_MESH, mesh.name
    if world:
        from remote_site import scenario_world  # only scenario runs need the generator

        scenario_world.apply(spec, scenario_world.parse_world(world))
    return spec.compile()
