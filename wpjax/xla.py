"""Per-program XLA options: env-heavy programs on CPU compile without XLA's fusion emitters.

On XLA's CPU backend (jaxlib 0.10), `xla_cpu_use_fusion_emitters=False` makes MJX env programs
(expert rollouts, bare env stepping) run faster, while it makes training programs compile
3-6x slower and run ~10% slower (BENCHMARKS.md, "CPU: XLA's fusion emitters"). A process-wide
XLA_FLAGS setting cannot serve both, so `env_jit` passes the option to the one program it
compiles. It is a no-op on other backends and on jaxlib >= 0.11, which no longer has the
option (and rejects unknown ones).
"""

from __future__ import annotations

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


def env_jit(fun: Callable, **jit_kwargs: Any) -> Callable:
    """`jax.jit(fun, **jit_kwargs)` with `env_compiler_options()` (for env-dominated programs)."""
    options = env_compiler_options()
    if options is not None:
        jit_kwargs["compiler_options"] = {**options, **jit_kwargs.get("compiler_options", {})}
    return jax.jit(fun, **jit_kwargs)
