"""Encoder, actor and critic of DrQ-v2 / S2P-DrQ-v2 in flax.linen.

Widths are config fields (paper defaults) so tests can shrink them. Every
module here handles ONE observation stream; the agents stack parameters of
several streams / Q heads along leading axes and evaluate them with vmap.
"""
from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# DrQ-v2 `utils.weight_init`: orthogonal weights, zero bias; conv with relu gain.
_linear_init = nn.initializers.orthogonal(scale=1.0)
_conv_init = nn.initializers.orthogonal(scale=math.sqrt(2.0))
_zeros = nn.initializers.zeros


def _dense(features: int, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, kernel_init=_linear_init, bias_init=_zeros, name=name)


CONV_IMPLS = ("xla", "im2col", "im2col_first")


class Conv3x3S2(nn.Module):
    """Conv 3x3, stride 2, pad 1 (params named and shaped as nn.Conv's).

    impl "xla": lax.conv_general_dilated (cuDNN on GPU). impl "im2col": nine
    strided slices + one matmul; same function and params, but its gradient
    stays fast inside lax.scan on XLA:CPU, where the conv gradient is ~10x
    slower inside a loop body than outside (measured, jax 0.10.2). Channel-
    padded and NCHW variants of "xla" were measured on an H100 and removed
    (docs/benchmarks.md). The Encoder's "im2col_first" is im2col for the first
    layer only (9 input channels, where cuDNN falls back to generic kernels) and
    "xla" after it; on an H100 it is slower than "xla" (5.85 vs 4.00 ms per S2P update).
    """

    features: int
    dtype: str = "float32"
    impl: str = "xla"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        cin = x.shape[-1]
        k = self.param("kernel", _conv_init, (3, 3, cin, self.features), jnp.float32)
        b = self.param("bias", _zeros, (self.features,), jnp.float32)
        dtype = jnp.dtype(self.dtype)
        x, k = x.astype(dtype), k.astype(dtype)
        if self.impl == "xla":
            y = jax.lax.conv_general_dilated(
                x, k, window_strides=(2, 2), padding=((1, 1), (1, 1)),
                dimension_numbers=("NHWC", "HWIO", "NHWC"))
        elif self.impl == "im2col":
            h, w = x.shape[1], x.shape[2]
            ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
            xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
            cols = [xp[:, i:i + 2 * ho - 1:2, j:j + 2 * wo - 1:2, :]
                    for i in range(3) for j in range(3)]
            y = jnp.concatenate(cols, -1) @ k.reshape(9 * cin, self.features)
        else:
            raise ValueError(f"conv_impl {self.impl!r}: use one of {', '.join(CONV_IMPLS)}")
        return y + b.astype(dtype)


def layer_impl(conv_impl: str, layer: int) -> str:
    """The Conv3x3S2 impl of encoder layer `layer` under the Encoder's `conv_impl`."""
    if conv_impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl {conv_impl!r}: use one of {', '.join(CONV_IMPLS)}")
    if conv_impl == "im2col_first":
        return "im2col" if layer == 0 else "xla"
    return conv_impl


class Encoder(nn.Module):
    """Conv stack on a uint8 frame stack (..., S, H, W, 3) -> flat features.

    Frames are stacked to channels (S*3, frame-major), scaled x/255 - 0.5
    (DrQ-v2). Conv 3x3, stride 2, pad 1, ReLU after every layer.
    `conv_dtype` sets the conv compute dtype (bf16 option); parameters and
    the output stay float32.
    """

    channels: Sequence[int] = (32, 64, 128, 256)
    conv_dtype: str = "float32"
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        *batch, s, h, w, c = obs.shape
        x = obs.reshape((-1, s, h, w, c))
        x = jnp.moveaxis(x, 1, 3).reshape((-1, h, w, s * c))  # (B, H, W, S*3)
        x = x.astype(jnp.float32) / 255.0 - 0.5
        for i, ch in enumerate(self.channels):
            x = nn.relu(Conv3x3S2(ch, self.conv_dtype, layer_impl(self.conv_impl, i), name=f"conv_{i}")(x))
        x = x.astype(jnp.float32)
        return x.reshape((*batch, -1))


class Trunk(nn.Module):
    """Linear(feature_dim) + LayerNorm + tanh, as DrQ-v2's actor/critic trunk."""

    feature_dim: int = 64

    @nn.compact
    def __call__(self, h: jnp.ndarray) -> jnp.ndarray:
        x = _dense(self.feature_dim, "linear")(h)
        x = nn.LayerNorm(epsilon=1e-5, name="ln")(x)
        return jnp.tanh(x)


class MLP(nn.Module):
    """Hidden ReLU layers then a linear output."""

    hidden_dims: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for i, d in enumerate(self.hidden_dims):
            x = nn.relu(_dense(d, f"hidden_{i}")(x))
        return _dense(self.out_dim, "out")(x)


class Actor(nn.Module):
    """Deterministic DrQ-v2 actor: trunk -> MLP -> tanh mean in [-1, 1]."""

    action_dim: int
    feature_dim: int = 64
    hidden_dims: Sequence[int] = (1024, 1024)

    @nn.compact
    def __call__(self, h: jnp.ndarray) -> jnp.ndarray:
        f = Trunk(self.feature_dim, name="trunk")(h)
        return jnp.tanh(MLP(self.hidden_dims, self.action_dim, name="policy")(f))


class GaussianActor(nn.Module):
    """SAC actor (DrQ / pytorch_sac): trunk -> MLP -> (mean, log_std) of a
    Gaussian before the tanh squash; log_std is tanh-scaled into its bounds."""

    action_dim: int
    feature_dim: int = 64
    hidden_dims: Sequence[int] = (1024, 1024)
    log_std_bounds: tuple = (-10.0, 2.0)

    @nn.compact
    def __call__(self, h: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        f = Trunk(self.feature_dim, name="trunk")(h)
        mu, log_std = jnp.split(MLP(self.hidden_dims, 2 * self.action_dim, name="policy")(f), 2, -1)
        lo, hi = self.log_std_bounds
        return mu, lo + 0.5 * (hi - lo) * (jnp.tanh(log_std) + 1.0)


class CategoricalActor(nn.Module):
    """MAPLE's task policy on pixels: trunk -> MLP -> logits over the primitives,
    clamped to [-logit_bound, logit_bound] as MAPLE's CategoricalPolicy."""

    num_choices: int
    feature_dim: int = 64
    hidden_dims: Sequence[int] = (1024, 1024)
    logit_bound: float = 10.0

    @nn.compact
    def __call__(self, h: jnp.ndarray) -> jnp.ndarray:
        f = Trunk(self.feature_dim, name="trunk")(h)
        logits = MLP(self.hidden_dims, self.num_choices, name="policy")(f)
        return jnp.clip(logits, -self.logit_bound, self.logit_bound)


class QHead(nn.Module):
    """One Q function on (trunk feature, action)."""

    hidden_dims: Sequence[int] = (1024, 1024)

    @nn.compact
    def __call__(self, f: jnp.ndarray, a: jnp.ndarray) -> jnp.ndarray:
        x = jnp.concatenate([f, a], axis=-1)
        return MLP(self.hidden_dims, 1, name="mlp")(x)[..., 0]


class Critic(nn.Module):
    """DrQ-v2 critic of one stream: one trunk shared by `num_q` Q heads.

    The heads are stacked parameters evaluated with nn.vmap; returns
    (num_q, ...) Q values.
    """

    feature_dim: int = 64
    hidden_dims: Sequence[int] = (1024, 1024)
    num_q: int = 2

    @nn.compact
    def __call__(self, h: jnp.ndarray, a: jnp.ndarray) -> jnp.ndarray:
        f = Trunk(self.feature_dim, name="trunk")(h)
        heads = nn.vmap(QHead, variable_axes={"params": 0},
                        split_rngs={"params": True}, in_axes=None, out_axes=0,
                        axis_size=self.num_q)
        return heads(self.hidden_dims, name="heads")(f, a)
