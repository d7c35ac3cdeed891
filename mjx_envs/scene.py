"""MjSpec assembly of the peg-in-hole scene: iiwa 14, 2F-85, peg, fixture, camera.

The robot is our own primitive-geometry model built from the figures in
`shared/ROBOT_FACTS.md` (read off MuJoCo Menagerie's `kuka_iiwa_14`, BSD-3, and
`robotiq_2f85`, BSD-2): the same kinematics, masses and inertias, joint ranges
and torque limits; boxes stand in for the link meshes (visual only).

The gripper's fingers are fixed closed and the peg is a rigid child of the
gripper (SPEC.md section 1: a friction-held peg is slower in MJX and drifts).
Only the contacts that matter are enabled, as explicit geom pairs: peg pieces
vs hole walls, fixture floor and table; a finger guard vs the hole walls.
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from mjx_envs import shapes

# iiwa 14 R820 (ROBOT_FACTS.md).
_LINKS = (
    # name, parent, pos, quat, mass, com, diag inertia, inertia quat, range
    ("link1", "base", (0, 0, 0.1575), (1, 0, 0, 0), 5.76, (0, -0.03, 0.12), (0.0333, 0.033, 0.0123), (1, 0, 0, 0), 2.96706),
    ("link2", "link1", (0, 0, 0.2025), (0, 0, 0.707107, 0.707107), 6.35, (0.0003, 0.059, 0.042), (0.0305, 0.0304, 0.011), (0, 0, 0.707107, 0.707107), 2.0944),
    ("link3", "link2", (0, 0.2045, 0), (0, 0, 0.707107, 0.707107), 3.5, (0, 0.03, 0.13), (0.025, 0.0238, 0.0076), (1, 0, 0, 0), 2.96706),
    ("link4", "link3", (0, 0, 0.2155), (0.707107, 0.707107, 0, 0), 3.5, (0, 0.067, 0.034), (0.017, 0.0164, 0.006), (0.707107, 0.707107, 0, 0), 2.0944),
    ("link5", "link4", (0, 0.1845, 0), (0, 0, 0.707107, 0.707107), 3.5, (0.0001, 0.021, 0.076), (0.01, 0.0087, 0.00449), (1, 0, 0, 0), 2.96706),
    ("link6", "link5", (0, 0, 0.2155), (0.707107, 0.707107, 0, 0), 1.8, (0, 0.0006, 0.0004), (0.0049, 0.0047, 0.0036), (0.707107, 0.707107, 0, 0), 2.0944),
    ("link7", "link6", (0, 0.081, 0), (0, 0, 0.707107, 0.707107), 1.2, (0, 0, 0.02), (0.001, 0.001, 0.001), (1, 0, 0, 0), 3.05433),
)
_LINK_EXTENTS = {
    "base": ((-0.136, -0.121384, 0.0), (0.121243, 0.121384, 0.1575)),
    "link1": ((-0.085491, -0.115686, -0.01), (0.085491, 0.085487, 0.287984)),
    "link2": ((-0.085057, -0.0855, -0.067999), (0.085929, 0.204501, 0.132107)),
    "link3": ((-0.068, -0.068, -0.01), (0.068, 0.114593, 0.283466)),
    "link4": ((-0.067998, -0.067993, -0.068), (0.067998, 0.1845, 0.114579)),
    "link5": ((-0.068, -0.068, -0.01), (0.068247, 0.09902, 0.267007)),
    "link6": ((-0.06617, -0.086486, -0.0707), (0.066164, 0.0809, 0.066914)),
    "link7": ((-0.051854, -0.051942, -0.0099), (0.051854, 0.051942, 0.045)),
}
TORQUE_LIMITS = (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)
HOME_QPOS = (0.0, 0.785398, 0.0, -1.5708, 0.0, 0.0, 0.0)
FLANGE_OFFSET = 0.045  # attachment_site on link7

# Robotiq 2F-85, closed (ROBOT_FACTS.md), in the gripper base frame.
_GRIPPER_MOUNT_Z = 0.007 + 0.0038
_GRIPPER_MASS = 1.0526
_GRIPPER_BODY_HALF = (0.045, 0.0375, 0.055)   # the body box, from the flange face to z = 0.11
_PAD_HALF = (0.011, 0.004, 0.009375)
_PAD_TIP_Z = 0.164052 + 0.009375  # farthest pad point from the flange when closed
PEG_GRIP_DEPTH = 0.004  # peg length held between the pads; the rest must fit the hole

# Fixture / scene layout (world frame, metres).
HOLE_XY = (0.60, 0.0)
FIXTURE_HEIGHT = 0.05
NOMINAL_TIP_HEIGHT = 0.04  # nominal peg-tip height above the hole surface at reset
# The fixed scene camera (world frame, metres; degrees).
SCENE_CAMERA_POS = (1.00, -0.62, 0.50)
SCENE_CAMERA_TARGET = (0.48, 0.0, 0.22)
SCENE_CAMERA_FOVY = 45.0

COLORS = {
    "robot": (0.85, 0.45, 0.10, 1.0),
    "gripper": (0.15, 0.15, 0.15, 1.0),
    "pad": (0.30, 0.30, 0.32, 1.0),
    "camera": (0.10, 0.10, 0.12, 1.0),
    "peg": (0.20, 0.45, 0.85, 1.0),
    "fixture": (0.75, 0.72, 0.65, 1.0),
    "floor": (0.45, 0.40, 0.35, 1.0),
    "table": (0.55, 0.55, 0.55, 1.0),
}
VISUAL_GROUP = 1      # seen by the camera, never collides
COLLISION_GROUP = 3   # collides, not drawn (the renderer skips group >= 3)
SITE_GROUP = 4        # code-only sites, hidden from MuJoCo's own renderer too


@dataclasses.dataclass(frozen=True)
class CameraMount:
    """Where the wrist camera's lens sits on the gripper and what it looks at (gripper frame, m).

    The gripper frame's z is the peg axis (z = 0 at the gripper's base on the flange,
    the peg tip at z = TIP_Z), x the fingers' closing direction. `aim_beyond_tip`: the
    camera looks at the point this far past the peg tip along the axis. `style` picks
    the printed bracket's geometry (`_add_camera_mount`).
    """
    lens: tuple[float, float, float]
    aim_beyond_tip: float
    style: str


CAMERA_MOUNTS = {
    # The first bracket: a 37.5 mm arm beside the gripper body, the housing square to the
    # gripper axis, the lens 85 mm off the axis and 128 mm above the tip; near contact the
    # peg hides the hole's opening (docs/env.md, "Camera mount").
    "bracket_v1": CameraMount(lens=(0.0, -0.085, 0.071), aim_beyond_tip=0.02, style="v1"),
    # Nearer, aimed lower, more oblique and on the diagonal, so that the hole's two near
    # edges and more of its opening stay in view beside the peg (docs/env.md, "Camera mount").
    "bracket_v2": CameraMount(lens=(-0.068, -0.068, 0.120), aim_beyond_tip=0.035, style="strut"),
}
DEFAULT_CAMERA_MOUNT = "bracket_v2"
D435_HALF = (0.045, 0.0125, 0.0125)   # RealSense D435i housing: 90 x 25 x 25 mm


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static scene options; changing any of them builds a new model."""
    task: str = "trapezoid"
    clearance: float = shapes.DEFAULT_CLEARANCE
    timestep: float = 0.005
    solver_iterations: int = 10
    ls_iterations: int = 10
    friction: float = 0.3
    camera_fovy: float = 42.0
    peg_mass: float = 0.05
    camera_mount: str = DEFAULT_CAMERA_MOUNT   # a key of CAMERA_MOUNTS


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Ids and static facts the env, controller and renderer need."""
    task: shapes.TaskGeometry
    peg_body: int
    tip_site: int
    camera: int
    hole_surface_z: float
    hole_xy: np.ndarray


def _box_geom(body, name, lo, hi, rgba, group=VISUAL_GROUP):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=(lo + hi) / 2,
                         size=(hi - lo) / 2, rgba=rgba, group=group, contype=0, conaffinity=0)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _add_prism(spec, body, name, prism: shapes.Prism, rgba, meshes: list, group=0):
    """A convex prism as an MJX box if it is a rectangle, else a <=16-vertex mesh, shared
    with every congruent prism before it (`meshes`: (centred prism, mesh name) so far)."""
    as_box = prism.as_box()
    common = dict(name=name, rgba=rgba, group=group, contype=0, conaffinity=0)
    if as_box is not None:
        centre, half, yaw = as_box
        return body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=centre, size=half,
                             quat=_yaw_quat(yaw), **common)
    for shape, mesh_name in meshes:
        placed = shapes.placement(shape, prism)
        if placed is not None:
            break
    else:
        shape, mesh_name = shapes.centred(prism), f"{name}_mesh"
        mesh = spec.add_mesh(name=mesh_name, uservert=shape.vertices().ravel().tolist())
        mesh.maxhullvert = shapes.MAX_MESH_VERTICES
        meshes.append((shape, mesh_name))
        placed = shapes.placement(shape, prism)
    pos, quat = placed
    return body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, pos=pos, quat=quat, **common)


def _look_at_quat(pos, target, up=(0.0, 0.0, -1.0)) -> np.ndarray:
    """Quaternion of a MuJoCo camera (looks along -z, y up) at pos aimed at target."""
    z = np.asarray(pos, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, y, z], axis=1).ravel())
    return quat


TIP_Z = _PAD_TIP_Z - PEG_GRIP_DEPTH + shapes.PEG_HEIGHT   # peg tip on the gripper axis


def camera_mount(name: str) -> CameraMount:
    """The named mount; a clear error for any other name."""
    if name not in CAMERA_MOUNTS:
        raise ValueError(f"camera_mount={name!r}; allowed: {', '.join(CAMERA_MOUNTS)}")
    return CAMERA_MOUNTS[name]


def _strut_ends(back: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(on the gripper body's side face, at the housing's back): a strut square to the axis."""
    if not 0.0 <= back[2] <= 2 * _GRIPPER_BODY_HALF[2]:
        raise ValueError(f"camera housing back at z={back[2]:.3f} m is beside no part of the gripper body")
    # s * back leaves the body's box at this s: where the strut meets the side face
    s = min(_GRIPPER_BODY_HALF[0] / max(abs(back[0]), 1e-9), _GRIPPER_BODY_HALF[1] / max(abs(back[1]), 1e-9))
    if s >= 1.0:
        raise ValueError("camera housing back is inside the gripper body")
    return np.array([s * back[0], s * back[1], back[2]]), np.asarray(back, float)


def mount_geometry(name: str) -> dict:
    """Lens pose, housing and strut of a mount, in the gripper frame (m); also for docs and tests."""
    mount = camera_mount(name)
    lens = np.asarray(mount.lens, float)
    quat = _look_at_quat(lens, (0.0, 0.0, TIP_Z + mount.aim_beyond_tip), up=(0.0, 0.0, -1.0))
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    out = {"lens": lens, "quat": quat, "rot": rot,
           "off_axis_deg": float(np.degrees(np.arccos(np.clip(-rot[2, 2], -1.0, 1.0))))}
    if mount.style == "strut":
        half = np.asarray(D435_HALF)
        out["body_centre"] = lens + rot @ np.array([0.0, 0.0, 0.001 + half[2]])
        out["strut"] = _strut_ends(lens + rot @ np.array([0.0, 0.0, 0.001 + 2 * half[2]]))
        out["bracket_length"] = float(np.linalg.norm(out["strut"][1] - out["strut"][0]))
    return out


def _add_camera_mount(gripper, name: str, fovy: float) -> None:
    """The wrist camera, its D435i housing and the printed bracket holding it.

    Housing and bracket are visual only (VISUAL_GROUP, no contact pair), and lie
    outside the camera's own view, also under the randomised camera pose
    (tests/test_camera_mount.py).
    """
    mount = camera_mount(name)
    g = mount_geometry(name)
    vis = dict(rgba=COLORS["camera"], group=VISUAL_GROUP, contype=0, conaffinity=0)
    if mount.style == "v1":
        cam_pos = g["lens"] + (0, 0, 0.014)   # the first bracket's geoms, unchanged
        _box_geom(gripper, "camera_bracket_vis", (-0.006, cam_pos[1] + 0.01, 0.06), (0.006, -0.0375, 0.07),
                  COLORS["camera"])
        _box_geom(gripper, "camera_body_vis", cam_pos + (-0.045, -0.0125, -0.013),
                  cam_pos + (0.045, 0.0125, -0.0), COLORS["camera"])
    elif mount.style == "strut":
        # Housing behind the lens, square to the view axis, its front face 1 mm behind the lens;
        # a straight printed arm, square to the peg axis, 20 mm wide and 8 mm thick, from the
        # housing's back to the gripper body's side face.
        gripper.add_geom(name="camera_body_vis", type=mujoco.mjtGeom.mjGEOM_BOX, pos=g["body_centre"],
                         size=D435_HALF, quat=g["quat"], **vis)
        a, b = g["strut"]
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        gripper.add_geom(name="camera_bracket_vis", type=mujoco.mjtGeom.mjGEOM_BOX, pos=(a + b) / 2,
                         size=(g["bracket_length"] / 2, 0.010, 0.004), quat=_yaw_quat(yaw), **vis)
    else:
        raise ValueError(f"camera mount style {mount.style!r}; allowed: v1, strut")
    gripper.add_camera(name="wrist_cam", pos=g["lens"], quat=g["quat"], fovy=fovy)


def build_spec(config: SceneConfig) -> tuple[mujoco.MjSpec, shapes.TaskGeometry]:
    geom = shapes.task_geometry(config.task, config.clearance)
    spec = mujoco.MjSpec()
    spec.modelname = f"peg_in_hole_{config.task}"
    spec.compiler.autolimits = True
    spec.compiler.degree = False
    opt = spec.option
    opt.timestep = config.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations = config.solver_iterations
    opt.ls_iterations = config.ls_iterations
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.visual.headlight.ambient = (0.3, 0.3, 0.3)
    spec.visual.headlight.diffuse = (0.0, 0.0, 0.0)
    spec.visual.headlight.specular = (0.0, 0.0, 0.0)

    world = spec.worldbody
    world.add_light(name="sun", pos=(0.6, 0.0, 2.0), dir=(0.0, 0.2, -1.0),
                    type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=(0.7, 0.7, 0.7),
                    specular=(0.0, 0.0, 0.0), castshadow=False)
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(1.0, 1.0, 0.01),
                   rgba=COLORS["table"], contype=0, conaffinity=0)

    # --- robot ---
    base = world.add_body(name="base", pos=(0, 0, 0))
    base.mass, base.ipos, base.inertia = 5.0, (-0.1, 0, 0.07), (0.05, 0.06, 0.03)
    base.explicitinertial = True
    _box_geom(base, "base_vis", *_LINK_EXTENTS["base"], COLORS["robot"])
    bodies = {"base": base}
    for i, (name, parent, pos, quat, mass, com, inertia, iquat, rng) in enumerate(_LINKS):
        body = bodies[parent].add_body(name=name, pos=pos, quat=quat)
        body.mass, body.ipos, body.inertia, body.iquat = mass, com, inertia, iquat
        body.explicitinertial = True
        body.add_joint(name=f"joint{i + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=(0, 0, 1),
                       range=(-rng, rng))
        _box_geom(body, f"{name}_vis", *_LINK_EXTENTS[name], COLORS["robot"])
        bodies[name] = body
    link7 = bodies["link7"]
    link7.add_site(name="attachment_site", pos=(0, 0, FLANGE_OFFSET), group=SITE_GROUP)

    # --- gripper: one rigid body at the flange (base rotated -90 deg about z) ---
    gripper = link7.add_body(name="gripper", pos=(0, 0, FLANGE_OFFSET + _GRIPPER_MOUNT_Z),
                             quat=(0.707107, 0, 0, -0.707107))
    gripper.mass, gripper.ipos, gripper.inertia = _GRIPPER_MASS, (0, 0, 0.06), (0.0025, 0.0025, 0.0012)
    gripper.explicitinertial = True
    _box_geom(gripper, "gripper_body_vis", (-_GRIPPER_BODY_HALF[0], -_GRIPPER_BODY_HALF[1], 0.0),
              (_GRIPPER_BODY_HALF[0], _GRIPPER_BODY_HALF[1], 2 * _GRIPPER_BODY_HALF[2]), COLORS["gripper"])
    half_w = geom.peg_half_extent_xy[0]
    pad_z = (_PAD_TIP_Z - 2 * _PAD_HALF[2], _PAD_TIP_Z)
    finger_x = half_w + _PAD_HALF[1]
    for side, s in (("left", -1), ("right", 1)):
        _box_geom(gripper, f"{side}_pad", (s * finger_x - _PAD_HALF[1], -_PAD_HALF[0], pad_z[0]),
                  (s * finger_x + _PAD_HALF[1], _PAD_HALF[0], pad_z[1]), COLORS["pad"])
        # finger link from the gripper body down to the pad
        _box_geom(gripper, f"{side}_finger_vis", (s * finger_x - 0.004, -0.01, 0.11),
                  (s * finger_x + 0.004, 0.01, pad_z[0]), COLORS["gripper"])
    _box_geom(gripper, "finger_guard", (-finger_x - _PAD_HALF[1], -_PAD_HALF[0], pad_z[0]),
              (finger_x + _PAD_HALF[1], _PAD_HALF[0], pad_z[1]), (0, 0, 0, 0), COLLISION_GROUP)

    _add_camera_mount(gripper, config.camera_mount, config.camera_fovy)

    # --- peg: rigid child of the gripper; peg frame z points back to the flange ---
    peg = gripper.add_body(name="peg", pos=(0, 0, TIP_Z), quat=(0, 1, 0, 0))
    peg.mass = config.peg_mass
    peg.ipos = (0, 0, shapes.PEG_HEIGHT / 2)
    peg.inertia = (1e-5, 1e-5, 1e-5)
    peg.explicitinertial = True
    meshes = []   # (centred prism, mesh name): congruent pieces share a mesh
    for i, piece in enumerate(geom.peg):
        _add_prism(spec, peg, f"peg_{i}", piece, COLORS["peg"], meshes)
    peg.add_site(name="peg_tip", pos=(0, 0, 0), group=SITE_GROUP)

    # --- fixture: hole walls, floor; top surface at FIXTURE_HEIGHT ---
    fixture = world.add_body(name="fixture", pos=(*HOLE_XY, FIXTURE_HEIGHT))
    for i, wall in enumerate(geom.hole_walls):
        _add_prism(spec, fixture, f"hole_wall_{i}", wall, COLORS["fixture"], meshes)
    _add_prism(spec, fixture, "fixture_floor", geom.fixture_floor, COLORS["floor"], meshes)
    fixture.add_site(name="hole_top", pos=(0, 0, 0), group=SITE_GROUP)
    fixture.add_site(name="hole_bottom", pos=(0, 0, -geom.hole_depth), group=SITE_GROUP)
    # fixed third-person camera (videos, mjx_envs.PegInHole.render(camera="scene")): front-left of
    # the arm, seeing the arm and the hole; on the static fixture body, so its id follows wrist_cam's
    scene_cam = np.array(SCENE_CAMERA_POS) - (*HOLE_XY, FIXTURE_HEIGHT)
    fixture.add_camera(name="scene_cam", pos=scene_cam,
                       quat=_look_at_quat(scene_cam, np.array(SCENE_CAMERA_TARGET) - (*HOLE_XY, FIXTURE_HEIGHT),
                                          up=(0.0, 0.0, 1.0)),
                       fovy=SCENE_CAMERA_FOVY)

    # --- actuators: joint torques ---
    for i, limit in enumerate(TORQUE_LIMITS):
        act = spec.add_actuator(name=f"torque{i + 1}", target=f"joint{i + 1}",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrlrange=(-limit, limit))
        act.set_to_motor()
        act.ctrlrange = (-limit, limit)

    # --- explicit contact pairs ---
    fixture_geoms = [f"hole_wall_{i}" for i in range(len(geom.hole_walls))] + ["fixture_floor"]
    for i in range(len(geom.peg)):
        for other in fixture_geoms + ["table"]:
            spec.add_pair(geomname1=f"peg_{i}", geomname2=other, condim=3,
                          friction=(config.friction, config.friction, 0.005, 0.0001, 0.0001))
    for other in fixture_geoms[:-1]:
        spec.add_pair(geomname1="finger_guard", geomname2=other, condim=3,
                      friction=(config.friction, config.friction, 0.005, 0.0001, 0.0001))

    spec.add_key(name="home", qpos=HOME_QPOS)
    return spec, geom


def build_model(config: SceneConfig | str = SceneConfig()) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compile the scene of a task; returns the C model and the ids the env needs."""
    if isinstance(config, str):
        config = SceneConfig(task=config)
    spec, geom = build_spec(config)
    model = spec.compile()
    name2id = lambda kind, name: mujoco.mj_name2id(model, kind, name)  # noqa: E731
    info = SceneInfo(
        task=geom,
        peg_body=name2id(mujoco.mjtObj.mjOBJ_BODY, "peg"),
        tip_site=name2id(mujoco.mjtObj.mjOBJ_SITE, "peg_tip"),
        camera=name2id(mujoco.mjtObj.mjOBJ_CAMERA, "wrist_cam"),
        hole_surface_z=FIXTURE_HEIGHT,
        hole_xy=np.array(HOLE_XY),
    )
    return model, info
