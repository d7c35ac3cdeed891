"""Curriculum domain randomisation (the paper's sim2real recipe, SPEC.md s6).

The paper randomises "light, appearance, camera pose, and dynamic parameters"
with a curriculum (after Yuan et al. 2024, Maniwhere) and gives no numbers;
every range below is our reading, chosen from the real setup (a D435i on a
3D-printed bracket, KUKA's Cartesian impedance mode, printed pegs and holes)
and documented field by field. docs/env.md "Domain randomisation and its
curriculum" has the table.

Strength. Every randomised quantity is drawn at full strength from a range
around its default, then pulled towards the default:

    value = default + strength * (sample - default),   strength in [0, 1]

which is sampling from the full range's bounds interpolated towards the
default (Maniwhere's schedulers move the bounds the same way). Strength 0
gives exactly the default look and dynamics, bit for bit (every perturbation
is multiplied by 0.0 and added), strength 1 the full ranges.
`curriculum_strength` ramps it linearly with the training frames.

Everything here is a pure, jittable function of one env (the caller vmaps);
the samples live in `State.info` (render params in "render_params", model
fields in "dr_*" keys, see `PegInHole.reset`), so randomising never recompiles.
Dynamics follow MuJoCo Playground's approach: per-env copies of model fields
(`mjx.Model.replace` inside the vmapped step), only fields MJX reads as arrays
at run time (contact pair friction, joint damping; not static-shape ones),
plus per-env OSC stiffness and a gain on the commanded target offsets.

Bit-identity at strength 0: the sampled look and dynamics equal the defaults
bit for bit (tested). An env run on them is not bit-identical to an env
without randomisation, only equal to float rounding: the two are different
XLA programs (per-env model fields are arrays, not compile-time constants),
and XLA fuses and orders their float arithmetic differently, even in the
reset's IK, which randomisation does not touch. Measured on CPU (square, 5
envs, tests/test_randomize.py): reset qpos up to 1.8e-7 rad apart, after 6
pressing and sliding steps 2.4e-7 rad and rewards 1.6e-6 apart; the 16-pixel
frames were identical.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_envs import render


@dataclasses.dataclass(frozen=True)
class DomainRandomization:
    """Full-strength ranges (strength 1). Ranges are (low, high) factors or +- half-widths.

    Light (the renderer's one directional light, a camera headlight and ambient):
    - light_tilt_deg: the light direction is tilted off its default by an angle
      up to this, uniform over the disc of directions (the lab's ceiling lights vs
      the sim's single light: the shading of the fixture's faces changes).
    - light_intensity: factor on the directional light's colour.
    - light_tint: +- per-channel factor on it (colour temperature of lamps).
    - ambient: factor on the ambient light (brighter / darker rooms).
    - headlight: grey light at the camera, added uniformly in [0, this] (the
      default scene has none; the real camera sees light from around the lens).
    Appearance (object colours; one draw per material, i.e. per distinct
    default colour, so a multi-piece peg or the hole walls stay one colour):
    - color_scale: brightness factor on the material's RGB.
    - color_shift: +- per-channel offset (hue), RGB in [0, 1], clipped.
    Camera pose (the wrist camera relative to its bracket, camera frame). The
    bracket is the sim's model, 3D printed (paper: "the range for randomizing
    the camera positions can be narrowed"), so only mounting tolerance:
    - cam_pos_mm: +- per axis, mm.
    - cam_rot_deg: +- per axis (axis-angle components), degrees.
    - fovy_deg: +- vertical field of view (42 deg default; lens / intrinsics spread).
    Dynamics (per-env model fields, controller stiffness and command gain):
    - friction: factor on the sliding friction of every contact pair (peg vs
      hole walls, floor and table; finger guard vs walls), 0.3 by default, so
      0.15-0.45: the real coefficient of printed plastic on plastic or
      aluminium is not known, +-50% around the sim's value.
    - joint_damping: viscous damping added per arm joint (0 by default), uniform
      in [0, this x M_jj] N m s/rad, with M_jj the joint's diagonal of the mass
      matrix at the nominal pose (3.0 ... 0.0022 kg m^2 from joint 1 to 7), so
      1/s: every joint is slowed by the same fraction (2/s is a fifth of the
      OSC's nullspace damping Kqd M, Kqd = 10/s; a flat N m s/rad range would
      barely touch joint 1 and stall the yaw joint). Unmodelled joint friction
      of the real arm, whose gearboxes grow with the joint's load; the OSC does
      not know it (it is not in M or qfrc_bias).
    - osc_kp: factor on the OSC stiffness Kp, drawn separately for position and
      orientation (Kd = 2 sqrt(Kp) follows: still critically damped). The real
      arm runs KUKA's Cartesian impedance mode, not our OSC, so how hard the peg
      presses on a wall for a given target offset differs.
    - action_gain: factor on the target offset per unit action, drawn separately
      for translation (5 mm) and yaw (0.05 rad): the real controller's latency
      and friction make the displacement per 40 ms step differ from the sim's.
    """

    light_tilt_deg: float = 30.0
    light_intensity: tuple[float, float] = (0.6, 1.4)
    light_tint: float = 0.1
    ambient: tuple[float, float] = (0.6, 1.4)
    headlight: float = 0.15
    color_scale: tuple[float, float] = (0.7, 1.3)
    color_shift: float = 0.08
    cam_pos_mm: float = 3.0
    cam_rot_deg: float = 2.0
    fovy_deg: float = 2.0
    friction: tuple[float, float] = (0.5, 1.5)
    joint_damping: float = 2.0
    osc_kp: tuple[float, float] = (0.75, 1.25)
    action_gain: tuple[float, float] = (0.8, 1.2)

    def validate(self) -> None:
        for name in ("light_intensity", "ambient", "color_scale", "friction", "osc_kp", "action_gain"):
            lo, hi = getattr(self, name)
            if not (0.0 < lo <= 1.0 <= hi):
                raise ValueError(f"{name}={(lo, hi)!r} must be a factor range with 0 < low <= 1 <= high")
        for name in ("light_tilt_deg", "light_tint", "headlight", "color_shift", "cam_pos_mm",
                     "cam_rot_deg", "fovy_deg", "joint_damping"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")
        if self.light_tilt_deg >= 90.0 or self.light_tint >= 1.0 or self.fovy_deg >= 40.0:
            raise ValueError("light_tilt_deg < 90, light_tint < 1 and fovy_deg < 40 are required")


def curriculum_strength(frames, start_frames: int, ramp_frames: int) -> jax.Array:
    """Linear ramp: 0 until `start_frames`, 1 from `start_frames + ramp_frames` on.

    `ramp_frames` 0 is a step at `start_frames`. Jittable in `frames`; float32 in [0, 1].
    """
    f = jnp.asarray(frames, jnp.float32) - float(start_frames)
    if ramp_frames <= 0:
        return (f >= 0.0).astype(jnp.float32)
    return jnp.clip(f / float(ramp_frames), 0.0, 1.0)


@struct.dataclass
class Dynamics:
    """One env's randomised model fields, OSC stiffness and command gain (the "dr_*" info keys)."""

    pair_friction: jax.Array  # (npair, 5), mjx.Model.pair_friction
    dof_damping: jax.Array    # (nv,), mjx.Model.dof_damping
    osc_kp: jax.Array         # (2,) Kp of position, orientation (OSCConfig.kp_pos, kp_rot)
    action_gain: jax.Array    # (2,) factor on the translation, yaw target offset per unit action

    INFO_KEYS = ("dr_pair_friction", "dr_dof_damping", "dr_osc_kp", "dr_action_gain")

    def to_info(self) -> dict:
        return dict(zip(self.INFO_KEYS, (self.pair_friction, self.dof_damping, self.osc_kp,
                                         self.action_gain)))

    @classmethod
    def from_info(cls, info: dict) -> "Dynamics | None":
        if "dr_pair_friction" not in info:
            return None
        return cls(*(info[k] for k in cls.INFO_KEYS))


def _toward(default, sample, strength):
    """default + strength * (sample - default)."""
    return default + strength * (sample - default)


def _uniform(key, shape, lo, hi):
    return jax.random.uniform(key, shape, jnp.float32, lo, hi)


def _material_groups(rgb: np.ndarray) -> tuple[np.ndarray, int]:
    """Index of each geom's material (distinct default colour) and the count."""
    _, inverse = np.unique(np.round(np.asarray(rgb, np.float64), 6), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    return inverse.astype(np.int32), int(inverse.max()) + 1


def _tangent_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(d, np.float64) / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    return e1.astype(np.float32), np.cross(d, e1).astype(np.float32)


def sample_render_params(key: jax.Array, tables: render.RenderTables, dr: DomainRandomization,
                         strength) -> render.RenderParams:
    """Per-env render params at `strength` (0: exactly `render.default_render_params`)."""
    p = render.default_render_params(tables)
    s = jnp.asarray(strength, jnp.float32)
    k = jax.random.split(key, 12)
    groups, n_mat = _material_groups(tables.rgb)
    # light direction: tilt by theta <= light_tilt_deg, uniform over the disc of directions
    e1, e2 = _tangent_basis(tables.light_dir)
    radius = math.tan(math.radians(dr.light_tilt_deg)) * jnp.sqrt(_uniform(k[0], (), 0.0, 1.0))
    phi = _uniform(k[1], (), 0.0, 2.0 * math.pi)
    offset = radius * (jnp.cos(phi) * e1 + jnp.sin(phi) * e2)
    light_dir = p.light_dir + s * offset          # the renderer normalises it
    light_factor = _uniform(k[2], (), *dr.light_intensity) * (
        1.0 + _uniform(k[3], (3,), -dr.light_tint, dr.light_tint))
    ambient_factor = _uniform(k[4], (), *dr.ambient)
    head = jnp.full((3,), 1.0, jnp.float32) * _uniform(k[5], (), 0.0, dr.headlight)
    scale = _uniform(k[6], (n_mat, 1), *dr.color_scale)[groups]
    shift = _uniform(k[7], (n_mat, 3), -dr.color_shift, dr.color_shift)[groups]
    rgb = jnp.clip(_toward(p.rgb, p.rgb * scale + shift, s), 0.0, 1.0)
    cam_pos = 1e-3 * dr.cam_pos_mm * _uniform(k[8], (3,), -1.0, 1.0)
    cam_rot = math.radians(dr.cam_rot_deg) * _uniform(k[9], (3,), -1.0, 1.0)
    fovy = dr.fovy_deg * _uniform(k[10], (), -1.0, 1.0)
    return render.RenderParams(
        rgb=rgb,
        light_dir=light_dir,
        light_diffuse=_toward(p.light_diffuse, p.light_diffuse * light_factor, s),
        head_diffuse=p.head_diffuse + s * head,
        ambient=_toward(p.ambient, p.ambient * ambient_factor, s),
        cam_pos=p.cam_pos + s * cam_pos,
        cam_rot=p.cam_rot + s * cam_rot,
        fovy=p.fovy + s * fovy,
    )


def default_dynamics(model, osc_config) -> Dynamics:
    """The model's own fields, the OSC's Kp and a command gain of 1 (what strength 0 gives)."""
    return Dynamics(pair_friction=jnp.asarray(model.pair_friction, jnp.float32),
                    dof_damping=jnp.asarray(model.dof_damping, jnp.float32),
                    osc_kp=jnp.asarray([osc_config.kp_pos, osc_config.kp_rot], jnp.float32),
                    action_gain=jnp.ones((2,), jnp.float32))


def sample_dynamics(key: jax.Array, model, osc_config, joint_inertia, dr: DomainRandomization,
                    strength) -> Dynamics:
    """Per-env dynamics at `strength` (0: exactly `default_dynamics`).

    `joint_inertia`: (nv,) diagonal of the mass matrix at the nominal pose (the
    damping's scale, see `DomainRandomization.joint_damping`).

    One friction factor per env scales the sliding columns (tangent 1 and 2) of
    every contact pair: the peg and the fixture are one material pair; the spin
    and rolling columns (unused with condim 3) are kept.
    """
    d = default_dynamics(model, osc_config)
    s = jnp.asarray(strength, jnp.float32)
    k = jax.random.split(key, 4)
    factor = _uniform(k[0], (), *dr.friction)
    column = jnp.asarray([1.0, 1.0, 0.0, 0.0, 0.0], jnp.float32)
    friction = d.pair_friction * (1.0 + column * (factor - 1.0))
    damping = d.dof_damping + _uniform(k[1], d.dof_damping.shape, 0.0, 1.0) * (
        dr.joint_damping * jnp.asarray(joint_inertia, jnp.float32))
    kp = d.osc_kp * _uniform(k[2], (2,), *dr.osc_kp)
    gain = _uniform(k[3], (2,), *dr.action_gain)
    return Dynamics(pair_friction=_toward(d.pair_friction, friction, s),
                    dof_damping=_toward(d.dof_damping, damping, s),
                    osc_kp=_toward(d.osc_kp, kp, s),
                    action_gain=_toward(d.action_gain, gain, s))


def ranges(tables: render.RenderTables | None, model, osc_config, joint_inertia, dr: DomainRandomization,
           strength: float = 1.0) -> dict:
    """(low, high) per randomised quantity at `strength` (numpy; for docs and tests).

    Bounds are elementwise: a sample at this strength lies inside them.
    """
    s = float(strength)
    tw = lambda default, lo, hi: (default + s * (lo - default), default + s * (hi - default))  # noqa: E731
    out = {}
    if tables is not None:
        light = np.asarray(tables.light_diffuse, np.float64)
        amb = np.asarray(tables.ambient, np.float64)
        rgb = np.asarray(tables.rgb, np.float64)
        lo_f, hi_f = dr.light_intensity[0] * (1 - dr.light_tint), dr.light_intensity[1] * (1 + dr.light_tint)
        out.update(
            light_tilt_rad=(0.0, math.atan(s * math.tan(math.radians(dr.light_tilt_deg)))),
            light_diffuse=tw(light, light * lo_f, light * hi_f),
            ambient=tw(amb, amb * dr.ambient[0], amb * dr.ambient[1]),
            head_diffuse=(np.asarray(tables.head_diffuse, np.float64),
                          np.asarray(tables.head_diffuse, np.float64) + s * dr.headlight),
            rgb=tuple(np.clip(b, 0.0, 1.0) for b in tw(rgb, rgb * dr.color_scale[0] - dr.color_shift,
                                                       rgb * dr.color_scale[1] + dr.color_shift)),
            cam_pos=(-s * 1e-3 * dr.cam_pos_mm * np.ones(3), s * 1e-3 * dr.cam_pos_mm * np.ones(3)),
            cam_rot=(-s * math.radians(dr.cam_rot_deg) * np.ones(3), s * math.radians(dr.cam_rot_deg) * np.ones(3)),
            fovy=(tables.fovy - s * dr.fovy_deg, tables.fovy + s * dr.fovy_deg))
    fr = np.asarray(model.pair_friction, np.float64)
    col = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
    damp = np.asarray(model.dof_damping, np.float64)
    kp = np.array([osc_config.kp_pos, osc_config.kp_rot], np.float64)
    out.update(
        pair_friction=tw(fr, fr * (1 + col * (dr.friction[0] - 1)), fr * (1 + col * (dr.friction[1] - 1))),
        dof_damping=(damp, damp + s * dr.joint_damping * np.asarray(joint_inertia, np.float64)),
        osc_kp=tw(kp, kp * dr.osc_kp[0], kp * dr.osc_kp[1]),
        action_gain=tw(np.ones(2), np.full(2, dr.action_gain[0]), np.full(2, dr.action_gain[1])))
    return out
