"""The networks of multi-task SAC, in equinox: MLPs that read the one-hot task id.

Every function here takes task-grouped arrays, ``[C, c, dim]`` as the suite's batch
lays them out (or ``[E, dim]`` when acting): a layer maps its last axis, whatever
comes before it.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
# the floor under 1 - tanh(u)^2 in log pi's tanh correction: mtrl's (mtsac.toml
# tanh_log_prob = "clamped", mtrl/agent/components/actor.py:46-67)
CLAMPED_TANH_EPS = 1e-6


class Dense(eqx.Module):
    """``x @ W^T + b`` over the last axis. equinox's own Linear maps one vector, and a
    task-grouped batch would need a vmap per leading axis."""

    weight: jax.Array  # [out, in]
    bias: jax.Array  # [out]

    def __init__(self, in_dim: int, out_dim: int, key: jax.Array):
        # Xavier-uniform weights, zero biases: mtrl's weight_init (mtsac.toml init_scheme)
        limit = math.sqrt(6.0 / (in_dim + out_dim))
        self.weight = jax.random.uniform(key, (out_dim, in_dim), minval=-limit, maxval=limit)
        self.bias = jnp.zeros(out_dim)

    def __call__(self, x: jax.Array) -> jax.Array:
        return x @ self.weight.T + self.bias


class MLP(eqx.Module):
    """ReLU between layers, none after the last."""

    layers: tuple[Dense, ...]

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, key: jax.Array):
        sizes = (in_dim, *hidden, out_dim)
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = tuple(Dense(a, b, k) for a, b, k in zip(sizes[:-1], sizes[1:], keys))

    def __call__(self, x: jax.Array) -> jax.Array:
        for layer in self.layers[:-1]:
            x = jax.nn.relu(layer(x))
        return self.layers[-1](x)


def policy(actor: MLP, obs: jax.Array, one_hot: jax.Array, log_std_min: float,
           log_std_max: float) -> tuple[jax.Array, jax.Array]:
    """The Gaussian's mean and log-std before the tanh. The log-std is tanh-rescaled into
    its bounds, as mtrl does (mtsac.toml log_std_transform, actor.py:421-425)."""
    mean, raw = jnp.split(actor(jnp.concatenate([obs, one_hot], axis=-1)), 2, axis=-1)
    log_std = log_std_min + 0.5 * (log_std_max - log_std_min) * (jnp.tanh(raw) + 1.0)
    return mean, log_std


def squashed_sample(mean: jax.Array, log_std: jax.Array, noise: jax.Array
                    ) -> tuple[jax.Array, jax.Array]:
    """tanh(mean + std * noise) and its log-density, with mtrl's tanh correction
    log(relu(1 - a^2) + 1e-6) of the action a."""
    gaussian = (-0.5 * noise ** 2 - log_std - LOG_SQRT_2PI).sum(-1)
    action = jnp.tanh(mean + jnp.exp(log_std) * noise)
    correction = jnp.log(jax.nn.relu(1.0 - action ** 2) + CLAMPED_TANH_EPS).sum(-1)
    return action, gaussian - correction


def twin_q(critics: tuple[MLP, MLP], obs: jax.Array, action: jax.Array,
           one_hot: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Q of both critics, ``[..., ]`` (the last axis of one dropped)."""
    x = jnp.concatenate([obs, action, one_hot], axis=-1)
    q1, q2 = (critic(x)[..., 0] for critic in critics)
    return q1, q2
