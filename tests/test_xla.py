"""env_jit: the CPU fusion-emitter option reaches env programs only where jaxlib knows it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import xla


@pytest.mark.parametrize("version, expected", [
    ((0, 10), xla.ENV_CPU_OPTIONS), ((0, 6), xla.ENV_CPU_OPTIONS), ((0, 11), None), ((1, 0), None),
])
def test_options_follow_jaxlib_version(monkeypatch, version, expected) -> None:
    monkeypatch.setattr(xla, "_jaxlib_version", lambda: version)
    assert xla.env_compiler_options() == expected


def test_no_options_off_cpu(monkeypatch) -> None:
    monkeypatch.setattr(xla, "_jaxlib_version", lambda: (0, 10))
    monkeypatch.setattr(xla.jax, "default_backend", lambda: "gpu")
    assert xla.env_compiler_options() is None


def test_env_jit_passes_options_and_keeps_other_kwargs(monkeypatch) -> None:
    seen = []
    real = jax.jit

    def spy(fun, **kw):
        seen.append(kw)
        return real(fun, **kw)

    monkeypatch.setattr(xla, "_jaxlib_version", lambda: (0, 10))
    monkeypatch.setattr(xla.jax, "jit", spy)
    f = xla.env_jit(lambda x, n: jnp.cumsum(x) * n, static_argnums=1)
    assert {"static_argnums": 1, "compiler_options": xla.ENV_CPU_OPTIONS} in seen
    assert all(kw.get("static_argnums") == 1 for kw in seen)
    x = jnp.arange(5.0)
    np.testing.assert_allclose(f(x, 3), np.cumsum(np.arange(5.0)) * 3)
    seen.clear()
    monkeypatch.setattr(xla, "_jaxlib_version", lambda: (0, 11))
    xla.env_jit(lambda x: x)
    assert seen == [{}]


def test_env_jit_nests_inside_jit_and_vmap() -> None:
    """compiler_options are refused on nested jits: inside a trace the plain jit is used."""
    f = xla.env_jit(lambda x: jnp.sin(x) * 2.0)
    x = jnp.linspace(0.0, 1.0, 4)
    want = np.sin(np.linspace(0.0, 1.0, 4)) * 2.0
    np.testing.assert_allclose(f(x), want, rtol=1e-6)
    np.testing.assert_allclose(jax.jit(lambda y: f(y) + 1.0)(x), want + 1.0, rtol=1e-6)
    np.testing.assert_allclose(jax.vmap(f)(x[:, None])[:, 0], want, rtol=1e-6)
    assert jax.eval_shape(f, x).shape == (4,)
