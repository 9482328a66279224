"""The youBot description: MuJoCo and Pinocchio agree, conventions hold, physics is sane.

Both sites trust ``common.robot_model`` for kinematics while the remote site simulates the
same MJCF in MuJoCo, so any disagreement here would show up as a misplaced AR overlay or
a wrong IK target.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from common.robot_model import (
    ARM_JOINTS,
    ARM_LIMITS_RAD,
    ARM_MOUNT_IN_BASE_M,
    ARM_VELOCITY_LIMIT_RAD_S,
    BASE_JOINTS,
    CANDLE_YOUBOT_RAD,
    DH_A1_M,
    DH_A2_M,
    DH_A3_M,
    DH_D1_M,
    DH_D5_M,
    GRIPPER_CLOSED_M,
    GRIPPER_JOINTS,
    GRIPPER_OPEN_M,
    ROBOT_MJCF,
    YOUBOT_LIMITS_RAD,
    ArmKinematics,
    model_to_youbot,
    youbot_to_model,
)
from tests.paths import REPO_ROOT

SCENE_MJCF = REPO_ROOT / "remote_site" / "world" / "scene.xml"
PLATFORM_TOP_M = 0.100
POS_TOL_M = 1e-6
ROT_TOL_RAD = 1e-6


# ----------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def kin() -> ArmKinematics:
    return ArmKinematics()


@pytest.fixture(scope="module")
def robot_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(ROBOT_MJCF))


@pytest.fixture(scope="module")
def scene_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(SCENE_MJCF))


def qadr(m: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    return np.array([m.jnt_qposadr[m.joint(n).id] for n in names])


def dofadr(m: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    return np.array([m.jnt_dofadr[m.joint(n).id] for n in names])


def act_ids(m: mujoco.MjModel, names: tuple[str, ...], suffix: str) -> np.ndarray:
    return np.array([m.actuator(n + suffix).id for n in names])


def site_pose(d: mujoco.MjData, name: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.site(name).xmat.reshape(3, 3)
    T[:3, 3] = d.site(name).xpos
    return T


def body_pose(d: mujoco.MjData, name: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.body(name).xmat.reshape(3, 3)
    T[:3, 3] = d.body(name).xpos
    return T


def random_arm_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(ARM_LIMITS_RAD[:, 0], ARM_LIMITS_RAD[:, 1], size=(n, 5))


def assert_same_pose(T_a: np.ndarray, T_b: np.ndarray) -> None:
    assert np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) < POS_TOL_M
    assert np.linalg.norm(pin.log3(T_a[:3, :3].T @ T_b[:3, :3])) < ROT_TOL_RAD


def tilted_grasp_ik(p_base: np.ndarray, tilt_rad: float, j5_rad: float) -> np.ndarray:
    """Closed-form arm IK: ee at ``p_base``, approach tilted forward from straight down.

    Only used to script the physics tests; the answer is checked against Pinocchio.
    """
    x, y, z = p_base - ARM_MOUNT_IN_BASE_M
    j1 = -np.arctan2(y, x)  # joint 1 turns about -z
    wrist_r = np.hypot(x, y) - DH_D5_M * np.sin(tilt_rad) - DH_A1_M
    wrist_h = z + DH_D5_M * np.cos(tilt_rad) - DH_D1_M
    c3 = (wrist_r**2 + wrist_h**2 - DH_A2_M**2 - DH_A3_M**2) / (2 * DH_A2_M * DH_A3_M)
    assert abs(c3) <= 1.0, "target out of reach"
    j3 = np.arccos(c3)
    j2 = np.arctan2(wrist_r, wrist_h) - np.arctan2(DH_A3_M * np.sin(j3), DH_A2_M + DH_A3_M * np.cos(j3))
    j4 = np.pi - tilt_rad - j2 - j3
    return np.array([j1, j2, j3, j4, j5_rad])


# ----------------------------------------------------------------- structure and limits


def test_robot_file_is_one_top_level_body(robot_model: mujoco.MjModel, scene_model: mujoco.MjModel) -> None:
    top = [robot_model.body(i).name for i in range(1, robot_model.nbody) if robot_model.body_parentid[i] == 0]
    assert top == ["base_link"]
    assert scene_model.body(1).name == "base_link"  # Pinocchio would parse the scene's robot too
    assert robot_model.opt.timestep == scene_model.opt.timestep == 0.002


def test_scene_loads_from_any_working_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    m = mujoco.MjModel.from_xml_path(str(SCENE_MJCF))
    for name in ("main", "overhead"):
        assert m.camera(name).id >= 0
    for name in ("object_red", "object_green", "object_yellow", "workpiece", "table_top", "obstacle_1", "floor"):
        assert m.geom(name).id >= 0


def test_joint_names_and_order(robot_model: mujoco.MjModel) -> None:
    names = [robot_model.joint(i).name for i in range(robot_model.njnt)]
    assert names == [*BASE_JOINTS, *ARM_JOINTS, *GRIPPER_JOINTS]
    actuators = [robot_model.actuator(i).name for i in range(robot_model.nu)]
    assert actuators == [
        "base_x_vel",
        "base_y_vel",
        "base_yaw_vel",
        *(n + "_pos" for n in ARM_JOINTS),
        *(n + "_pos" for n in GRIPPER_JOINTS),
    ]


def test_mjcf_arm_ranges_equal_model_limits(robot_model: mujoco.MjModel, kin: ArmKinematics) -> None:
    for i, name in enumerate(ARM_JOINTS):
        j = robot_model.joint(name)
        assert robot_model.jnt_limited[j.id]
        np.testing.assert_allclose(robot_model.jnt_range[j.id], ARM_LIMITS_RAD[i], atol=1e-9)
        a = robot_model.actuator(name + "_pos")
        np.testing.assert_allclose(robot_model.actuator_ctrlrange[a.id], ARM_LIMITS_RAD[i], atol=1e-9)
    idx = kin.arm_idx_q
    np.testing.assert_allclose(kin.model.lowerPositionLimit[idx], ARM_LIMITS_RAD[:, 0], atol=1e-9)
    np.testing.assert_allclose(kin.model.upperPositionLimit[idx], ARM_LIMITS_RAD[:, 1], atol=1e-9)
    for name in GRIPPER_JOINTS:
        np.testing.assert_allclose(
            robot_model.jnt_range[robot_model.joint(name).id], [GRIPPER_CLOSED_M, GRIPPER_OPEN_M]
        )
    assert ARM_VELOCITY_LIMIT_RAD_S.shape == (5,) and np.all(ARM_VELOCITY_LIMIT_RAD_S > 0)


def test_conversions_round_trip_and_limits_map_exactly() -> None:
    rng = np.random.default_rng(1)
    q_model = random_arm_q(rng, 20)
    for q in q_model:
        np.testing.assert_allclose(youbot_to_model(model_to_youbot(q)), q, atol=1e-12)
    np.testing.assert_array_equal(youbot_to_model(CANDLE_YOUBOT_RAD), np.zeros(5))
    np.testing.assert_array_equal(youbot_to_model(YOUBOT_LIMITS_RAD[:, 0]), ARM_LIMITS_RAD[:, 0])
    np.testing.assert_array_equal(youbot_to_model(YOUBOT_LIMITS_RAD[:, 1]), ARM_LIMITS_RAD[:, 1])
    np.testing.assert_allclose(model_to_youbot(ARM_LIMITS_RAD.T), YOUBOT_LIMITS_RAD.T, atol=1e-12)
    assert np.all(ARM_LIMITS_RAD[:, 0] < 0) and np.all(ARM_LIMITS_RAD[:, 1] > 0)  # candle inside


# ------------------------------------------------------------------------- kinematics


def test_mujoco_and_pinocchio_agree_on_robot_file(robot_model: mujoco.MjModel, kin: ArmKinematics) -> None:
    d = mujoco.MjData(robot_model)
    arm = qadr(robot_model, ARM_JOINTS)
    for q in random_arm_q(np.random.default_rng(2), 50):
        d.qpos[:] = 0
        d.qpos[arm] = q
        mujoco.mj_kinematics(robot_model, d)
        assert_same_pose(site_pose(d, "ee"), kin.frame_in_base(q, "ee"))
        assert np.linalg.norm(d.site("marker").xpos - kin.marker_in_base(q)) < POS_TOL_M


def test_mujoco_scene_in_base_frame_agrees_with_pinocchio(scene_model: mujoco.MjModel, kin: ArmKinematics) -> None:
    d = mujoco.MjData(scene_model)
    arm, base = qadr(scene_model, ARM_JOINTS), qadr(scene_model, BASE_JOINTS)
    rng = np.random.default_rng(3)
    for q in random_arm_q(rng, 50):
        d.qpos[base] = rng.uniform([-2, -2, -np.pi], [2, 2, np.pi])
        d.qpos[arm] = q
        mujoco.mj_kinematics(scene_model, d)
        base_from_world = np.linalg.inv(body_pose(d, "base_link"))
        assert_same_pose(base_from_world @ site_pose(d, "ee"), kin.frame_in_base(q, "ee"))
        marker_in_base = (base_from_world @ np.append(d.site("marker").xpos, 1.0))[:3]
        assert np.linalg.norm(marker_in_base - kin.marker_in_base(q)) < POS_TOL_M
        assert abs(d.body("base_link").xpos[2]) < 1e-12  # base frame stays on the floor


def test_pinocchio_full_model_base_joints_match_mujoco(robot_model: mujoco.MjModel, kin: ArmKinematics) -> None:
    """Pinocchio folds the three planar joints into one composite joint: same order (x, y, yaw)."""
    base_jid = next(i for i, n in enumerate(kin.model.names) if "base_x" in n)
    base_idx = kin.model.joints[base_jid].idx_q
    assert kin.model.joints[base_jid].nq == 3
    d = mujoco.MjData(robot_model)
    pdata = kin.model.createData()
    rng = np.random.default_rng(4)
    for q_arm in random_arm_q(rng, 10):
        q_base = rng.uniform([-2, -2, -np.pi], [2, 2, np.pi])
        d.qpos[:] = 0
        d.qpos[qadr(robot_model, BASE_JOINTS)] = q_base
        d.qpos[qadr(robot_model, ARM_JOINTS)] = q_arm
        mujoco.mj_kinematics(robot_model, d)
        q = kin.full_q(q_arm)
        q[base_idx : base_idx + 3] = q_base
        pin.framesForwardKinematics(kin.model, pdata, q)
        assert_same_pose(site_pose(d, "ee"), pdata.oMf[kin.model.getFrameId("ee")].homogeneous)


def test_candle_pose_points_straight_up(robot_model: mujoco.MjModel, kin: ArmKinematics) -> None:
    q = youbot_to_model(CANDLE_YOUBOT_RAD)
    T = kin.frame_in_base(q, "ee")
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-12)  # approach axis = world up
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)  # finger opening along base +x
    d = mujoco.MjData(robot_model)
    mujoco.mj_kinematics(robot_model, d)
    mujoco.mj_comPos(robot_model, d)
    np.testing.assert_allclose(d.site("arm_base").xpos, ARM_MOUNT_IN_BASE_M, atol=1e-12)
    np.testing.assert_allclose(ARM_MOUNT_IN_BASE_M[2], PLATFORM_TOP_M)
    j2_anchor = d.xanchor[robot_model.joint("arm_joint_2").id]
    np.testing.assert_allclose(j2_anchor, ARM_MOUNT_IN_BASE_M + [DH_A1_M, 0, DH_D1_M], atol=1e-12)
    np.testing.assert_allclose(T[:2, 3], j2_anchor[:2], atol=1e-12)  # directly above joint 2
    expected_z = PLATFORM_TOP_M + DH_D1_M + DH_A2_M + DH_A3_M + DH_D5_M
    assert T[2, 3] == pytest.approx(expected_z, abs=1e-12)
    assert expected_z == pytest.approx(0.7545)


def test_positive_j2_tilts_arm_forward(kin: ArmKinematics) -> None:
    T0, T1 = kin.frame_in_base(np.zeros(5)), kin.frame_in_base(np.array([0, 0.3, 0, 0, 0]))
    assert T1[0, 3] > T0[0, 3] + 0.1 and T1[2, 3] < T0[2, 3]
    # joint 1 turns about -z (youBot convention): positive j1 swings the arm towards -y
    assert kin.frame_in_base(np.array([0, 0.5, 0, 0, 0.0]))[1, 3] == pytest.approx(0.0, abs=1e-12)
    assert kin.frame_in_base(np.array([0.5, 0.5, 0, 0, 0.0]))[1, 3] < -0.05


def test_marker_is_small_blue_and_non_colliding(robot_model: mujoco.MjModel) -> None:
    g = robot_model.geom("marker_sphere")
    assert robot_model.geom_type[g.id] == mujoco.mjtGeom.mjGEOM_SPHERE
    assert robot_model.geom_size[g.id][0] == pytest.approx(0.02)
    assert robot_model.geom_contype[g.id] == 0 and robot_model.geom_conaffinity[g.id] == 0
    rgba = robot_model.mat_rgba[robot_model.geom_matid[g.id]]
    np.testing.assert_allclose(rgba, [0.1, 0.2, 0.9, 1.0])
    d = mujoco.MjData(robot_model)
    d.qpos[qadr(robot_model, ARM_JOINTS)] = [0.4, 0.8, 1.0, 0.9, 1.2]
    mujoco.mj_kinematics(robot_model, d)
    np.testing.assert_allclose(d.site("marker").xpos, d.geom("marker_sphere").xpos, atol=1e-12)


def test_gripper_gap_open_clears_4cm_and_closes_to_zero(robot_model: mujoco.MjModel) -> None:
    d = mujoco.MjData(robot_model)
    fingers = qadr(robot_model, GRIPPER_JOINTS)

    def inner_gap() -> float:
        mujoco.mj_kinematics(robot_model, d)
        x_ee = d.site("ee").xmat.reshape(3, 3)[:, 0]
        faces = []
        for name, sign in (("gripper_finger_left_col", 1), ("gripper_finger_right_col", -1)):
            centre = d.geom(name).xpos - d.site("ee").xpos
            faces.append(centre @ x_ee - sign * robot_model.geom(name).size[0])
        return faces[0] - faces[1]

    d.qpos[fingers] = GRIPPER_CLOSED_M
    assert inner_gap() == pytest.approx(0.0, abs=1e-9)
    d.qpos[fingers] = GRIPPER_OPEN_M
    assert 0.045 <= inner_gap() <= 0.05


def test_collision_bits(scene_model: mujoco.MjModel) -> None:
    m = scene_model

    def collide(a: str, b: str) -> bool:
        ga, gb = m.geom(a).id, m.geom(b).id
        return bool(m.geom_contype[ga] & m.geom_conaffinity[gb] or m.geom_contype[gb] & m.geom_conaffinity[ga])

    robot_bodies = {m.body("base_link").id} | {b for b in range(m.nbody) if m.body_rootid[b] == m.body("base_link").id}
    robot_geoms = [m.geom(i).name for i in range(m.ngeom) if m.geom_bodyid[i] in robot_bodies]
    for i, a in enumerate(robot_geoms):
        for b in robot_geoms[i + 1 :]:
            assert not collide(a, b), (a, b)
        assert not collide(a, "floor"), a
    for world in ("table_top", "object_red", "obstacle_1"):
        for part in ("base_platform", "wheel_fl", "arm_link_3_col", "gripper_finger_left_col"):
            assert collide(part, world), (part, world)
    assert collide("object_red", "floor") and collide("object_red", "object_green")


def test_main_camera_frames_the_workspace(scene_model: mujoco.MjModel) -> None:
    """The side camera sees the table, the cubes and the arm from candle down to the table."""
    m, d = scene_model, mujoco.MjData(scene_model)
    mujoco.mj_forward(m, d)
    cam = m.camera("main")
    assert m.cam_fovy[cam.id] == pytest.approx(58)
    R, p = d.cam_xmat[cam.id].reshape(3, 3), d.cam_xpos[cam.id]
    width, height = 640, 480
    f = (height / 2) / np.tan(np.radians(m.cam_fovy[cam.id]) / 2)

    def pixel(point: np.ndarray) -> tuple[float, float]:
        c = R.T @ (point - p)  # camera looks along -z, x right, y up
        assert c[2] < 0
        return (width - 1) / 2 + f * c[0] / -c[2], (height - 1) / 2 - f * c[1] / -c[2]

    points = [d.geom(n).xpos for n in ("object_red", "object_green", "object_yellow", "workpiece")]
    points += [d.site("ee").xpos, d.site("marker").xpos, d.site("arm_base").xpos]  # candle pose
    points += [np.array([x, y, 0.11]) for x in (0.33, 0.73) for y in (-0.35, 0.35)]  # table top
    for point in points:
        u, v = pixel(point)
        assert 10 <= u <= width - 10 and 10 <= v <= height - 10, point
    assert 1.2 <= np.linalg.norm(p - d.body("table").xpos) <= 1.5


# ---------------------------------------------------------------------------- physics


def test_arm_holds_pose_under_gravity(scene_model: mujoco.MjModel) -> None:
    m, d = scene_model, mujoco.MjData(scene_model)
    arm, arm_v, arm_u = qadr(m, ARM_JOINTS), dofadr(m, ARM_JOINTS), act_ids(m, ARM_JOINTS, "_pos")
    for target in (np.array([0.3, 1.2, 0.4, 0.2, 0.5]), np.array([-1.0, -0.8, -1.5, -1.2, -2.0])):
        mujoco.mj_resetData(m, d)
        d.qpos[arm] = target
        d.ctrl[arm_u] = target
        mujoco.mj_forward(m, d)
        worst = 0.0
        for _ in range(int(1.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
            worst = max(worst, float(np.abs(d.qpos[arm] - target).max()))
            assert np.all(d.qpos[arm] >= ARM_LIMITS_RAD[:, 0] - 1e-3)
            assert np.all(d.qpos[arm] <= ARM_LIMITS_RAD[:, 1] + 1e-3)
        assert worst < 2e-3
        assert np.abs(d.qpos[arm] - target).max() < 1e-3
        assert np.abs(d.qvel[arm_v]).max() < 1e-3


def test_arm_tracks_slow_ramp_without_overshoot(scene_model: mujoco.MjModel) -> None:
    m, d = scene_model, mujoco.MjData(scene_model)
    arm, arm_u = qadr(m, ARM_JOINTS), act_ids(m, ARM_JOINTS, "_pos")
    q0, v = np.array([0.3, 0.4, 0.8, 0.6, 0.2]), np.array([0.2, 0.2, -0.2, 0.2, 0.2])
    d.qpos[arm] = q0
    d.ctrl[arm_u] = q0
    steps = int(1.5 / m.opt.timestep)
    errors = []
    for i in range(steps):
        ref = q0 + v * min((i + 1) * m.opt.timestep, 1.0)
        d.ctrl[arm_u] = ref
        mujoco.mj_step(m, d)
        errors.append(d.qpos[arm] - ref)
    errors = np.array(errors)
    assert np.abs(errors).max() < 5e-3  # lag ~ 20 ms * 0.2 rad/s
    assert np.abs(errors[-100:]).max() < 1e-3  # settled, no ringing


def test_base_tracks_world_frame_velocity(scene_model: mujoco.MjModel) -> None:
    m, d = scene_model, mujoco.MjData(scene_model)
    base, base_v = qadr(m, BASE_JOINTS), dofadr(m, BASE_JOINTS)
    base_u = np.array([m.actuator(n + "_vel").id for n in BASE_JOINTS])
    # start 0.5 m behind the start pose, turned, away from the table and obstacles
    for start, cmd, axis in (
        ([-0.5, 0.0, 0.0], [-0.5, 0.0, 0.0], 0),
        ([-0.5, 0.0, 1.0], [-0.5, 0.0, 0.0], 0),  # world frame: heading does not matter
        ([-0.5, 0.0, 0.7], [0.0, -0.5, 0.0], 1),
        ([-0.5, 0.0, 0.0], [0.0, 0.0, 0.5], 2),
    ):
        mujoco.mj_resetData(m, d)
        d.qpos[base] = start
        d.ctrl[base_u] = cmd
        for _ in range(int(1.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
        moved = d.qpos[base] - start
        assert moved[axis] == pytest.approx(cmd[axis], rel=0.05)
        others = [i for i in range(3) if i != axis]
        assert np.abs(moved[others]).max() < 2e-3  # arm reaction turns the base ~1 mrad
        assert d.qvel[base_v][axis] == pytest.approx(cmd[axis], rel=0.03)  # frictionloss / kv
    # the steady state tracks a brisk 0.8 m/s within a few percent
    mujoco.mj_resetData(m, d)
    d.qpos[base] = [-0.5, 0.0, 0.0]
    d.ctrl[base_u] = [-0.8, 0.0, 0.0]
    for _ in range(int(0.5 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    assert d.qvel[base_v[0]] == pytest.approx(-0.8, rel=0.02)


def test_gripper_grasps_and_lifts_cube(scene_model: mujoco.MjModel, kin: ArmKinematics) -> None:
    """Open, descend on the yellow cube, close, lift 5 cm: the cube rises with the gripper."""
    m, d = scene_model, mujoco.MjData(scene_model)
    arm, arm_u = qadr(m, ARM_JOINTS), act_ids(m, ARM_JOINTS, "_pos")
    fingers, finger_u = qadr(m, GRIPPER_JOINTS), act_ids(m, GRIPPER_JOINTS, "_pos")
    mujoco.mj_forward(m, d)
    cube0 = d.body("object_yellow").xpos.copy()
    tilt, j5 = 0.4, np.pi / 2  # approach 23 deg off vertical; fingers open horizontally
    pre, grasp, lift = (tilted_grasp_ik(cube0 + [0, 0, dz], tilt, j5) for dz in (0.08, 0.0, 0.05))
    for q, dz in ((pre, 0.08), (grasp, 0.0), (lift, 0.05)):
        assert np.all((q > ARM_LIMITS_RAD[:, 0]) & (q < ARM_LIMITS_RAD[:, 1]))
        np.testing.assert_allclose(kin.frame_in_base(q)[:3, 3], cube0 + [0, 0, dz], atol=1e-9)

    def move(q_goal: np.ndarray, finger_goal: float, seconds: float) -> None:
        q_start = d.ctrl[arm_u].copy()
        steps = int(round(seconds / m.opt.timestep))
        for i in range(steps):
            s = min(1.0, (i + 1) / (0.8 * steps))
            d.ctrl[arm_u] = q_start + (3 * s**2 - 2 * s**3) * (q_goal - q_start)
            d.ctrl[finger_u] = finger_goal
            mujoco.mj_step(m, d)

    d.qpos[arm] = pre
    d.ctrl[arm_u] = pre
    d.qpos[fingers] = GRIPPER_OPEN_M
    mujoco.mj_forward(m, d)
    move(pre, GRIPPER_OPEN_M, 0.2)
    move(grasp, GRIPPER_OPEN_M, 0.8)
    assert np.linalg.norm(d.body("object_yellow").xpos - cube0) < 2e-3  # not knocked over
    move(grasp, GRIPPER_CLOSED_M, 0.5)
    gap = d.qpos[fingers].sum()
    assert gap == pytest.approx(0.035, abs=2e-3)  # stopped by the 3.5 cm cube
    move(lift, GRIPPER_CLOSED_M, 1.0)
    move(lift, GRIPPER_CLOSED_M, 0.3)
    cube = d.body("object_yellow").xpos
    assert cube[2] - cube0[2] == pytest.approx(0.05, abs=3e-3)
    assert np.linalg.norm(cube - d.site("ee").xpos) < 3e-3  # held at the tool centre point
