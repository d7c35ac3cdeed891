"""Image augmentation: DrQ-v2 random shift; SVEA random overlay (procedural textures).

DrQ-v2 pads by 4 with replicate padding and bilinearly samples a grid shifted
by an integer number of pixels in [0, 2*pad]; with align_corners=False and
integer shifts that is exactly an integer crop, which is what we do (cheaper
and exact on uint8). One shift per sample, shared by all frames of its stack.

Random overlay (SVEA, Hansen et al. 2021) blends each sample with a "natural"
image: (1 - alpha) x + alpha img. Their images come from Places365; offline
and without new dependencies we use a fixed bank of procedural textures
(`texture_bank`: fractal value noise, stripes, checkers with random colours).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def random_shift(rng: jax.Array, obs: jnp.ndarray, pad: int = 4) -> jnp.ndarray:
    """Shift each sample of obs (B, ..., H, W, C) by an integer in [-pad, pad]^2."""
    b = obs.shape[0]
    h, w = obs.shape[-3], obs.shape[-2]
    lead = obs.ndim - 3  # axes before H
    widths = [(0, 0)] * lead + [(pad, pad), (pad, pad), (0, 0)]
    padded = jnp.pad(obs, widths, mode="edge")
    return jax.vmap(lambda x, s: _crop(x, s, h, w))(padded, shifts_for(rng, b, pad))


def _crop(x: jnp.ndarray, shift: jnp.ndarray, h: int, w: int) -> jnp.ndarray:
    """Crop (..., H+2p, W+2p, C) at offset (dy, dx) to (..., H, W, C)."""
    start = [0] * (x.ndim - 3) + [shift[0], shift[1], 0]
    size = list(x.shape[:-3]) + [h, w, x.shape[-1]]
    return jax.lax.dynamic_slice(x, start, size)


def shifts_for(rng: jax.Array, batch: int, pad: int = 4) -> jnp.ndarray:
    """The (dy, dx) offsets in [0, 2 pad] that `random_shift` draws for this rng
    (also the crops of a padded replay buffer, `replay.gather`)."""
    return jax.random.randint(rng, (batch, 2), 0, 2 * pad + 1)


# ------------------------------------------------------------------ random overlay

TEXTURE_KINDS = ("fractal_noise", "stripes", "checkers")


def texture_bank(rng: jax.Array, num: int, h: int, w: int) -> jnp.ndarray:
    """`num` procedural RGB textures (num, h, w, 3) uint8, a pure function of rng.

    Image i is of kind TEXTURE_KINDS[i % 3] (balanced): 4-octave value noise
    (bilinearly upsampled random grids), or sinusoidal stripes / checkers at a
    random angle, frequency and phase; each maps its pattern t in [0, 1] onto
    a random two-colour gradient.
    """
    yy, xx = jnp.meshgrid(jnp.linspace(0.0, 1.0, h), jnp.linspace(0.0, 1.0, w), indexing="ij")

    def one(i, key):
        k_noise, k_ang, k_freq, k_phase, k_col = jax.random.split(key, 5)
        grids = jax.random.split(k_noise, 4)
        noise = sum(0.5 ** o * jax.image.resize(jax.random.uniform(grids[o], (2 ** (o + 2),) * 2),
                                                (h, w), "linear") for o in range(4))
        noise = (noise - noise.min()) / (noise.max() - noise.min() + 1e-6)
        ang = jax.random.uniform(k_ang, (), maxval=math.pi)
        freq = jax.random.uniform(k_freq, (), minval=2.0, maxval=12.0)
        phase = jax.random.uniform(k_phase, (2,), maxval=2 * math.pi)
        u = xx * jnp.cos(ang) + yy * jnp.sin(ang)
        v = -xx * jnp.sin(ang) + yy * jnp.cos(ang)
        stripes = 0.5 + 0.5 * jnp.sin(2 * math.pi * freq * u + phase[0])
        checkers = (jnp.floor(freq * u + phase[0]) + jnp.floor(freq * v + phase[1])) % 2
        t = jnp.stack([noise, stripes, checkers])[i % len(TEXTURE_KINDS)][..., None]
        c0, c1 = jax.random.uniform(k_col, (2, 3))
        return jnp.round(255.0 * ((1.0 - t) * c0 + t * c1)).astype(jnp.uint8)

    return jax.vmap(one)(jnp.arange(num), jax.random.split(rng, num))


def random_overlay(rng: jax.Array, obs: jnp.ndarray, images: jnp.ndarray,
                   alpha: float = 0.5) -> jnp.ndarray:
    """SVEA's overlay (1 - alpha) obs + alpha img, rounded back to obs' dtype (uint8).

    obs (B, F, S, H, W, 3): one image of `images` (N, H, W, 3) drawn per
    (sample, stream), the same for every frame of its stack.
    """
    idx = jax.random.randint(rng, obs.shape[:2], 0, images.shape[0])
    img = jnp.asarray(images)[idx][:, :, None].astype(jnp.float32)       # (B, F, 1, H, W, 3)
    mixed = (1.0 - alpha) * obs.astype(jnp.float32) + alpha * img
    if jnp.issubdtype(obs.dtype, jnp.integer):
        info = jnp.iinfo(obs.dtype)
        mixed = jnp.clip(jnp.round(mixed), info.min, info.max)
    return mixed.astype(obs.dtype)
