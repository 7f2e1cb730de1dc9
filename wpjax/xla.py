"""Per-program XLA options: env-heavy programs on CPU compile without XLA's fusion emitters.

On XLA's CPU backend (jaxlib 0.10), `xla_cpu_use_fusion_emitters=False` makes MJX env programs
(expert rollouts, bare env stepping) run faster, while it makes training programs compile
3-6x slower and run 5-20% slower (BENCHMARKS.md, "CPU: quick presets and the test suite"). A
process-wide XLA_FLAGS setting cannot serve both, so `env_jit` passes the option to the one
program it compiles. It is a no-op on other backends and on jaxlib >= 0.11, which no longer has the
option (and rejects unknown ones).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from importlib import metadata
from typing import Any

import jax

ENV_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def _jaxlib_version() -> tuple[int, int]:
    try:
        major, minor = metadata.version("jaxlib").split(".")[:2]
        return int(major), int(minor)
    except (metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def env_compiler_options() -> dict[str, Any] | None:
    """`ENV_CPU_OPTIONS` when the default backend is CPU and jaxlib < 0.11, else None."""
    if jax.default_backend() != "cpu" or _jaxlib_version() >= (0, 11):
        return None
    return dict(ENV_CPU_OPTIONS)


def _top_level() -> bool:
    """True outside any JAX trace (where `compiler_options` may be passed to a jit)."""
    try:  # private, but present on every jaxlib that takes the option (< 0.11)
        from jax._src.core import trace_state_clean
    except ImportError:
        return False
    return bool(trace_state_clean())


def env_jit(fun: Callable, **jit_kwargs: Any) -> Callable:
    """`jax.jit(fun, **jit_kwargs)` with `env_compiler_options()` (for env-dominated programs).

    JAX accepts `compiler_options` on top-level jits only, so a call made inside another trace
    (e.g. a sweep that jits or vmaps around the rollout) goes to the plain jit, and compiles
    with the options of the program it lands in.
    """
    options = env_compiler_options()
    plain = jax.jit(fun, **jit_kwargs)
    if options is None:
        return plain
    merged = {**options, **jit_kwargs.get("compiler_options", {})}
    top = jax.jit(fun, **{**jit_kwargs, "compiler_options": merged})

    @functools.wraps(fun)
    def call(*args: Any, **kwargs: Any) -> Any:
        return (top if _top_level() else plain)(*args, **kwargs)

    # ahead-of-time lowering (`call.lower(*args).compile()`) of the program a call would run
    call.lower = lambda *args, **kwargs: (top if _top_level() else plain).lower(*args, **kwargs)
    return call
