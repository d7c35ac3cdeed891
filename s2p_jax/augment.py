"""Image augmentation: DrQ-v2 random shift.

DrQ-v2 pads by 4 with replicate padding and bilinearly samples a grid shifted
by an integer number of pixels in [0, 2*pad]; with align_corners=False and
integer shifts that is exactly an integer crop, which is what we do (cheaper
and exact on uint8). One shift per sample, shared by all frames of its stack.
"""
from __future__ import annotations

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
