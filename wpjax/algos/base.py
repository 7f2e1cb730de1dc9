"""The `Policy` interface shared by all algorithms, and helpers used by several of them."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from wpjax.checks import check_shape

__all__ = [
    "Policy",
    "MLP",
    "focal_loss",
    "build_trunk",
    "wavelet_aux_losses",
    "check_obs_history",
    "check_batch",
]


@dataclasses.dataclass(frozen=True)
class Policy:
    """An imitation policy: pure `init`, `loss`, `act` functions plus horizons and its config.

    - `init(key, dataset) -> params` with params = {"net": trained, "aux": frozen constants}.
    - `loss(params, batch, *, key) -> (scalar, metrics dict)`; batch: `data.Batch` windows of
      `window` frames (obs (B, T, D), action (B, T, A)), normalisation happens inside.
    - `act(params, obs_history, *, key) -> actions`: UNBATCHED, (obs_horizon, obs_dim) ->
      (action_horizon, action_dim) in env units; pure, vmap it over environments.
    - `pad_before` / `pad_after`: window padding used by the data sampler (DP semantics).
    """

    name: str
    init: Callable[..., Any]
    loss: Callable[..., Any]
    act: Callable[..., Any]
    obs_horizon: int
    action_horizon: int
    window: int
    use_ema: bool
    config: Any
    pad_before: int = 0
    pad_after: int = 0


class MLP(nn.Module):
    """Plain MLP: (..., in) -> (..., features[-1]); activation between layers only."""

    features: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = nn.relu

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, f in enumerate(self.features):
            x = nn.Dense(f)(x)
            if i < len(self.features) - 1:
                x = self.activation(x)
        return x


def focal_loss(logits: jax.Array, target: jax.Array, gamma: float = 2.0) -> jax.Array:
    """Mean focal loss (BeT): logits (..., K), integer target (...) -> scalar."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    logpt = jnp.take_along_axis(logp, target[..., None].astype(jnp.int32), axis=-1)[..., 0]
    pt = jnp.exp(logpt)
    return jnp.mean(-((1.0 - pt) ** gamma) * logpt)


def build_trunk(cfg: Any, **fields: Any) -> nn.Module:
    """Flax trunk module from its config, with data-dependent `fields` filled in.

    `cfg` is a `wpjax.nn` config (MinGPTConfig, WaveletConfig -> BeT trunks; TDiffConfig,
    DPWaveletConfig -> diffusion trunks) or any object with `make(**fields) -> nn.Module`.
    Only the fields the config has are replaced (e.g. out_dim, block_size, action_dim).
    """
    if hasattr(cfg, "make"):
        return cfg.make(**fields)
    from wpjax import nn as wnn

    table = {
        wnn.MinGPTConfig: wnn.MinGPT,
        wnn.WaveletConfig: wnn.WaveletNet,
        wnn.TDiffConfig: wnn.TransformerForDiffusion,
        wnn.DPWaveletConfig: wnn.DPWavelet,
    }
    module = table.get(type(cfg))
    if module is None:
        raise TypeError(
            f"trunk config must be one of {[c.__name__ for c in table]} or have make(), "
            f"got {type(cfg).__name__}"
        )
    names = {f.name for f in dataclasses.fields(cfg)}
    cfg = dataclasses.replace(cfg, **{k: v for k, v in fields.items() if k in names})
    return module(config=cfg)


def wavelet_aux_losses(aux: Any) -> tuple[jax.Array, jax.Array]:
    """(L_approx, L_detail) of a trunk's aux (both 0 for MinGPT / empty aux)."""
    if aux is None:
        return jnp.zeros(()), jnp.zeros(())
    details = getattr(aux, "details", ())
    approx = getattr(aux, "approx", ())
    if len(details) == 0 and len(approx) == 0:
        return jnp.zeros(()), jnp.zeros(())
    from wpjax.losses import wavelet_losses

    la, ld = wavelet_losses(aux)
    return jnp.asarray(la), jnp.asarray(ld)


def check_batch(batch: Any, min_steps: int) -> None:
    """ValueError unless batch.obs (B, T, D), batch.action (B, T2, A) have T, T2 >= min_steps."""
    for name in ("obs", "action"):
        x = getattr(batch, name, None)
        if x is None or getattr(x, "ndim", 0) != 3:
            raise ValueError(
                f"batch.{name} must have shape (batch, time, channels), "
                f"got {getattr(x, 'shape', type(x).__name__)}"
            )
        if x.shape[1] < min_steps:
            raise ValueError(f"batch.{name} needs >= {min_steps} time steps, got {x.shape}")
    if batch.obs.shape[0] != batch.action.shape[0]:
        raise ValueError(f"batch.obs {batch.obs.shape} and batch.action {batch.action.shape} "
                         "have different batch sizes")


def check_obs_history(obs_history: jax.Array, obs_horizon: int, obs_dim: int) -> None:
    """Raise ValueError unless obs_history is UNBATCHED (obs_horizon, obs_dim)."""
    check_shape("obs_history", obs_history, (obs_horizon, obs_dim), "(obs_horizon, obs_dim)")
