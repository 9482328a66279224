"""The robot as Rerun shapes: each visual geom of the shared model, posed by Pinocchio.

The same description the simulator runs (common/robot/youbot.xml) and the AR preview
draws; here its primitives become Boxes3D / Cylinders3D / Capsules3D / Ellipsoids3D. The
geoms fixed on the base are logged once; the arm's are batched per shape type (one entity
each, one pose per instance), so an arm state costs a few log calls, not one per link.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
import rerun as rr

from common.robot_model import ARM_JOINTS, ROBOT_MJCF
from common.rerun import entities as ent
from common.transforms import quat_from_matrix, transform_points


@dataclass
class ShapeBatch:
    """All geoms of one primitive type on one part of the robot (base or arm)."""

    kind: str  # Box | Cylinder | Capsule | Sphere
    geoms: list[int] = field(default_factory=list)
    names: list[str] = field(default_factory=list)
    sizes: list[list[float]] = field(default_factory=list)  # half sizes | (length, radius)
    colors: list[list[int]] = field(default_factory=list)
    offsets: list[np.ndarray] = field(default_factory=list)  # the primitive's origin in its geom frame

    def shape(self) -> object:
        """Sizes, colours and names: logged once, static."""
        common = dict(colors=self.colors, labels=self.names, show_labels=False, fill_mode="solid")
        if self.kind == "Box":
            return rr.Boxes3D(half_sizes=self.sizes, **common)
        if self.kind == "Sphere":
            return rr.Ellipsoids3D(half_sizes=self.sizes, **common)
        lengths, radii = [s[0] for s in self.sizes], [s[1] for s in self.sizes]
        if self.kind == "Cylinder":  # Rerun's cylinder is centred on its centre along +z, like coal's
            return rr.Cylinders3D(lengths=lengths, radii=radii, **common)
        return rr.Capsules3D(lengths=lengths, radii=radii, **common)

    def poses(self, base_from_geoms: list[np.ndarray]) -> object:
        """Only the instance poses: a partial update (building whole archetypes cost ~1 ms each)."""
        centres = np.array([transform_points(p, o) for p, o in zip(base_from_geoms, self.offsets)])
        xyzw = np.array([np.roll(quat_from_matrix(p[:3, :3]), -1) for p in base_from_geoms])
        archetype = {
            "Box": rr.Boxes3D,
            "Sphere": rr.Ellipsoids3D,
            "Cylinder": rr.Cylinders3D,
            "Capsule": rr.Capsules3D,
        }[self.kind]
        if self.kind == "Capsule":
            return archetype.from_fields(translations=centres, quaternions=xyzw)
        return archetype.from_fields(centers=centres, quaternions=xyzw)


def _add(batch: ShapeBatch, index: int, name: str, geometry: object, color: np.ndarray) -> bool:
    kind = type(geometry).__name__
    if kind == "Box":
        size = [float(h) for h in geometry.halfSide]
    elif kind == "Sphere":
        size = [float(geometry.radius)] * 3
    elif kind in ("Cylinder", "Capsule"):
        size = [2 * float(geometry.halfLength), float(geometry.radius)]
    else:
        return False  # meshes: none in the model
    # Rerun's capsule starts at its origin; coal's is centred: shift by half its length.
    offset = np.array([0.0, 0.0, -float(geometry.halfLength)]) if kind == "Capsule" else np.zeros(3)
    batch.geoms.append(index)
    batch.names.append(name)
    batch.sizes.append(size)
    batch.colors.append([int(255 * c) for c in color])
    batch.offsets.append(offset)
    return True


class RobotShapes:
    """The visual geoms, batched, and their poses in the base frame for any arm configuration."""

    def __init__(self) -> None:
        models = pin.buildModelsFromMJCF(str(ROBOT_MJCF))
        self.model, self.visual = models[0], models[2]
        self.data, self.visual_data = self.model.createData(), pin.GeometryData(self.visual)
        self._arm_idx_q = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in ARM_JOINTS])
        self._base_frame = self.model.getFrameId("base_link")
        first_arm_joint = min(self.model.getJointId(n) for n in ARM_JOINTS)
        batches: dict[tuple[str, str], ShapeBatch] = defaultdict(lambda: ShapeBatch(""))
        for i, g in enumerate(self.visual.geometryObjects):
            part = "arm" if g.parentJoint >= first_arm_joint else "base"
            key = (part, type(g.geometry).__name__)
            batch = batches[key]
            batch.kind = key[1]
            _add(batch, i, g.name, g.geometry, g.meshColor)
        self.base = {f"{ent.ROBOT}/base/{k[1].lower()}": b for k, b in batches.items() if k[0] == "base" and b.geoms}
        self.arm = {f"{ent.ROBOT}/arm/{k[1].lower()}": b for k, b in batches.items() if k[0] == "arm" and b.geoms}

    def base_from_geoms(self, q_arm_rad: np.ndarray) -> dict[int, np.ndarray]:
        """4x4 pose of every geom in the base frame, by geom index."""
        q = pin.neutral(self.model)
        q[self._arm_idx_q] = q_arm_rad
        pin.framesForwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.visual, self.visual_data)
        base_from_world = self.data.oMf[self._base_frame].inverse()
        return {
            i: (base_from_world * self.visual_data.oMg[i]).homogeneous for i in range(len(self.visual.geometryObjects))
        }

    def shapes(self) -> dict[str, object]:
        """Entity path -> static shape, for every batch."""
        return {path: b.shape() for path, b in {**self.base, **self.arm}.items()}

    def poses(self, q_arm_rad: np.ndarray, *, arm: bool) -> dict[str, object]:
        """Entity path -> instance poses, for the arm's batches (or the base's, logged once)."""
        poses = self.base_from_geoms(q_arm_rad)
        return {path: b.poses([poses[i] for i in b.geoms]) for path, b in (self.arm if arm else self.base).items()}
