"""Random shift vs numpy edge-pad + crop, and DrQ-v2's grid_sample reading."""
import jax
import numpy as np

from s2p_jax import augment


def test_random_shift_matches_numpy_pad_crop():
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, size=(6, 3, 12, 10, 3), dtype=np.uint8)
    key = jax.random.key(3)
    out = np.asarray(jax.jit(augment.random_shift, static_argnums=2)(key, obs, 4))
    shifts = np.asarray(augment.shifts_for(key, 6, 4))
    assert out.dtype == np.uint8 and out.shape == obs.shape
    for i in range(6):
        padded = np.pad(obs[i], [(0, 0), (4, 4), (4, 4), (0, 0)], mode="edge")
        dy, dx = shifts[i]
        np.testing.assert_array_equal(out[i], padded[:, dy:dy + 12, dx:dx + 10])
    assert len({tuple(s) for s in shifts}) > 1


def test_integer_grid_sample_is_a_crop():
    """DrQ-v2's grid: linspace(-1+e, 1-e, h+2p)[:h] + 2s/(h+2p), align_corners=False.

    Unnormalised x = ((g + 1) * W - 1) / 2 lands exactly on pixel i + s.
    """
    h, p = 96, 4
    w = h + 2 * p
    eps = 1.0 / w
    base = np.linspace(-1.0 + eps, 1.0 - eps, w)[:h]
    for s in range(2 * p + 1):
        g = base + 2.0 * s / w
        x = ((g + 1.0) * w - 1.0) / 2.0
        np.testing.assert_allclose(x, np.arange(h) + s, atol=1e-9)
