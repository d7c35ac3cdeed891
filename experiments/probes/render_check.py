"""Compare our JAX renderer with MuJoCo's OpenGL renderer on random states.

python -m experiments.probes.render_check --task=square --out=/tmp/rc [--num_states=20]
(--task=test uses the small built-in test scene.) Needs MUJOCO_GL=osmesa
(set here if unset) and Debian's libosmesa6. Writes ours | mujoco | seg-diff
PNGs and prints segmentation agreement and mean abs RGB difference.
"""
from __future__ import annotations

import os

from mjx_envs import xla_flags; xla_flags.set_mujoco_gl_default()  # noqa: E402,E702

import mjx_envs  # noqa: E402,F401  (XLA flags before jax)

import pathlib  # noqa: E402

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from experiments import validate  # noqa: E402
from mjx_envs import render as R  # noqa: E402

# Small scene: table plane, a fixture of 4 boxes around a 30 mm square hole on
# a base plate, a hexagonal and a triangular mesh prism peg, a box "finger",
# robot-link-like capsule / cylinder / sphere, a camera looking down.
TEST_SCENE_XML = """
<mujoco model="render_test">
  <visual><headlight ambient="0.15 0.15 0.15" diffuse="0.3 0.3 0.3" specular="0 0 0"/></visual>
  <asset>
    <mesh name="hexprism" vertex="0.012 0 0  0.006 0.0104 0  -0.006 0.0104 0  -0.012 0 0
      -0.006 -0.0104 0  0.006 -0.0104 0  0.012 0 0.03  0.006 0.0104 0.03  -0.006 0.0104 0.03
      -0.012 0 0.03  -0.006 -0.0104 0.03  0.006 -0.0104 0.03"/>
    <mesh name="triprism" vertex="0.015 0 0  -0.0075 0.013 0  -0.0075 -0.013 0
      0.015 0 0.03  -0.0075 0.013 0.03  -0.0075 -0.013 0.03"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 1" dir="0.3 0.2 -1" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
    <geom name="table" type="plane" size="0.5 0.5 0.01" rgba="0.6 0.55 0.5 1"/>
    <geom name="base" type="box" pos="0 0 0.005" size="0.05 0.05 0.005" rgba="0.2 0.4 0.8 1"/>
    <geom name="wall_n" type="box" pos="0 0.0325 0.025" size="0.05 0.0175 0.015" rgba="0.2 0.4 0.8 1"/>
    <geom name="wall_s" type="box" pos="0 -0.0325 0.025" size="0.05 0.0175 0.015" rgba="0.2 0.4 0.8 1"/>
    <geom name="wall_e" type="box" pos="0.0325 0 0.025" size="0.0175 0.015 0.015" rgba="0.2 0.4 0.8 1"/>
    <geom name="wall_w" type="box" pos="-0.0325 0 0.025" size="0.0175 0.015 0.015" rgba="0.2 0.4 0.8 1"/>
    <geom name="collision_only" type="box" pos="0 0 0.2" size="0.02 0.02 0.02" group="3"/>
    <geom name="invisible" type="box" pos="0 0 0.15" size="0.02 0.02 0.02" rgba="1 0 0 0"/>
    <body name="peg_hex" pos="0.05 0.06 0.06">
      <freejoint/>
      <geom type="mesh" mesh="hexprism" rgba="0.9 0.3 0.2 1"/>
    </body>
    <body name="peg_tri" pos="-0.06 0.05 0.07">
      <freejoint/>
      <geom type="mesh" mesh="triprism" rgba="0.3 0.8 0.3 1"/>
    </body>
    <body name="finger" pos="0.0 -0.07 0.09">
      <freejoint/>
      <geom type="box" size="0.008 0.02 0.015" rgba="0.8 0.8 0.2 1"/>
    </body>
    <body name="link" pos="-0.06 -0.05 0.1" euler="0 1.2 0.3">
      <freejoint/>
      <geom type="capsule" size="0.012 0.025" rgba="0.7 0.7 0.7 1"/>
      <geom type="cylinder" pos="0 0.03 0" size="0.01 0.015" rgba="0.4 0.4 0.45 1"/>
      <geom type="sphere" pos="0 -0.03 0" size="0.012" rgba="0.9 0.6 0.9 1"/>
    </body>
    <camera name="wrist_cam" pos="0.005 -0.01 0.25" xyaxes="1 0 0 0 1 0" fovy="45"/>
  </worldbody>
</mujoco>
"""


def test_scene_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(TEST_SCENE_XML)


def load_task(task: str, overview: bool = False):
    """(model, camera name) for a task; 'test' is the built-in scene.

    overview: add a fixed camera above the hole (tilted 0.35 rad) so the
    fixture and hole are checked too, not only what the wrist camera sees.
    """
    if task == "test":
        return test_scene_model(), "wrist_cam"
    from mjx_envs import scene  # the lead's scene builder
    if not overview:
        out = scene.build_model(task)
        return (out[0] if isinstance(out, tuple) else out), "wrist_cam"
    spec = scene.build_spec(scene.SceneConfig(task=task))[0]
    x, y = scene.HOLE_XY
    tilt = 0.35
    spec.worldbody.add_camera(
        name="overview", pos=(x, y - 0.16 * np.sin(tilt), scene.FIXTURE_HEIGHT + 0.16 * np.cos(tilt)),
        quat=(np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0), fovy=45.0)
    return spec.compile(), "overview"


def random_states(model: mujoco.MjModel, num: int, seed: int = 0,
                  pos_scale: float = 0.02, rot_scale: float = 0.3):
    """MjData of random qpos perturbations around keyframe 0 (or qpos0)."""
    rng = np.random.default_rng(seed)
    base = model.key_qpos[0].copy() if model.nkey else model.qpos0.copy()
    out = []
    for _ in range(num):
        d = mujoco.MjData(model)
        qpos = base.copy()
        for j in range(model.njnt):
            a = model.jnt_qposadr[j]
            t = model.jnt_type[j]
            if t == mujoco.mjtJoint.mjJNT_FREE:
                qpos[a:a + 3] += rng.uniform(-pos_scale, pos_scale, 3)
                q = np.zeros(4)
                mujoco.mju_axisAngle2Quat(q, rng.normal(size=3), rng.uniform(0, rot_scale))
                mujoco.mju_mulQuat(qpos[a + 3:a + 7], q, qpos[a + 3:a + 7].copy())
            elif t in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                s = rot_scale if t == mujoco.mjtJoint.mjJNT_HINGE else pos_scale
                v = qpos[a] + rng.uniform(-s, s)
                if model.jnt_limited[j]:
                    v = np.clip(v, *model.jnt_range[j])
                qpos[a] = v
        d.qpos[:] = qpos
        mujoco.mj_forward(model, d)
        out.append(d)
    return out


def env_reset_states(task: str, model: mujoco.MjModel, num: int, seed: int = 0):
    """MjData at the env's random reset poses (qpos from PegInHole.reset)."""
    from mjx_envs import env as E  # the lead's env
    peg = E.PegInHole(E.EnvConfig(task=task))
    keys = jax.random.split(jax.random.PRNGKey(seed), num)
    qpos = np.asarray(jax.jit(jax.vmap(lambda k: peg.reset(k).data.qpos))(keys))
    out = []
    for q in qpos:
        d = mujoco.MjData(model)
        d.qpos[:] = q
        mujoco.mj_forward(model, d)
        out.append(d)
    return out


def mujoco_frames(model, datas, camera, height, width):
    """MuJoCo RGB and geom-id segmentation (-1 = background or non-geom)."""
    r = mujoco.Renderer(model, height, width)
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0  # sites are markers for code, not in the camera image
    rgbs, segs = [], []
    try:
        for d in datas:
            r.disable_segmentation_rendering()
            r.update_scene(d, camera=camera, scene_option=opt)
            rgbs.append(r.render().copy())
            r.enable_segmentation_rendering()
            r.update_scene(d, camera=camera, scene_option=opt)
            s = r.render()
            seg = np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1)
            segs.append(seg)
    finally:
        r.close()
    return np.stack(rgbs), np.stack(segs)


def our_frames(model, datas, camera, height, width, shadows=None):
    """Our renderer, vmapped over the states."""
    tables = R.build_render_tables(model, camera, height, width, shadows=shadows)
    params = R.default_render_params(tables)
    inputs = jax.tree.map(lambda *x: np.stack(x), *[R.render_inputs(d) for d in datas])
    fn = jax.jit(jax.vmap(lambda x: R.render_with_segmentation(tables, params, x)))
    img, seg = fn(inputs)
    return np.asarray(img), np.asarray(seg)


def agreement(seg_a, seg_b) -> float:
    return float(np.mean(seg_a == seg_b))


def _diff_image(seg_a, seg_b):
    img = np.zeros(seg_a.shape + (3,), np.uint8)
    img[seg_a == seg_b] = 40
    img[seg_a != seg_b] = (255, 0, 255)
    return img


def build_parser():
    ap = validate.Parser(prog="python -m experiments.probes.render_check", description=__doc__.splitlines()[0])
    validate.tasks_flag(ap, ["test"], help="peg/hole tasks, space-separated, or test (a small scene)",
                        extra=("test",))
    ap.add_argument("--out", default="/tmp/render_check", help="directory of the comparison PNGs")
    ap.add_argument("--num_states", type=int, default=20, help="states compared per task")
    ap.add_argument("--size", type=int, default=96, help="image side in pixels")
    validate.bool_flag(ap, "shadows", default=None,
                       help="cast shadows or not [default: follow the first light's castshadow, like MuJoCo]")
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed of the states")
    ap.add_argument("--states", choices=["env", "perturb"], default="env",
                    help="env: PegInHole.reset states (falls back to perturb)")
    validate.bool_flag(ap, "overview", help="render from a fixed camera above the hole instead of wrist_cam")
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    from PIL import Image

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = args.tasks
    rows = []
    for task in tasks:
        model, cam = load_task(task, args.overview)
        datas, source = None, "qpos perturbation"
        if task != "test" and args.states == "env":
            try:
                datas, source = env_reset_states(task, model, args.num_states, args.seed), "env reset"
            except Exception as e:  # noqa: BLE001  (env still in progress)
                print(f"# {task}: env reset unavailable ({e!r}); perturbing keyframe 0")
        if datas is None:
            datas = random_states(model, args.num_states, args.seed)
        print(f"# {task}: {len(datas)} states from {source}, camera {cam}", flush=True)
        H = W = args.size
        ours, our_seg = our_frames(model, datas, cam, H, W,
                                    args.shadows)
        theirs, their_seg = mujoco_frames(model, datas, cam, H, W)
        agree = [agreement(a, b) for a, b in zip(our_seg, their_seg)]
        mad = float(np.mean(np.abs(ours.astype(float) - theirs.astype(float))))
        for i in range(len(datas)):
            tile = np.concatenate([ours[i], theirs[i], _diff_image(our_seg[i], their_seg[i])], 1)
            Image.fromarray(tile).resize((tile.shape[1] * 3, tile.shape[0] * 3),
                                         Image.NEAREST).save(out / f"{task}{'_overview' if args.overview else ''}_{i:03d}.png")
        rows.append((task, np.mean(agree), np.min(agree), mad))
    print(f"{'task':<12} {'seg agree (mean)':>17} {'(min)':>8} {'mean |dRGB|':>12}")
    for task, mean, mn, mad in rows:
        print(f"{task:<12} {100 * mean:16.2f}% {100 * mn:7.2f}% {mad:12.1f}")
    return rows


if __name__ == "__main__":
    main()
