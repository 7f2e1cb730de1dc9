"""Tiny-matrix Cholesky and triangular solves as unrolled arithmetic (for batched MJX physics).

MJX factors an `(nv, nv)` matrix several times per physics step: the mass matrix, then the
Newton solver's Hessian at every iteration, each followed by two triangular solves. Push-T
has nv = 5, so with thousands of envs vmapped these are batches of 5x5 problems. JAX hands
each batch to a library: LAPACK (`potrf`, `trsm`) on a CPU, cuSOLVER and cuBLAS on a GPU.
That is one opaque call per factorisation, which XLA cannot fuse with its neighbours; a GPU
profile of the eval program put these calls at a third of the env step's kernel time
(BENCHMARKS.md, "Evaluation against the original env").

`install_unrolled_lowerings()` re-registers the lowering of `lax.linalg.cholesky_p` and
`lax.linalg.triangular_solve_p`, for real matrices of at most `MAX_UNROLLED` rows, as the
textbook algorithms written out entry by entry (`cholesky_unrolled`,
`triangular_solve_unrolled`): plain elementwise HLO that XLA fuses. Larger or complex
matrices keep JAX's own lowering. The math is the same; the float rounding can differ in the
last bits. A failed factorisation gives NaN from the first non-positive pivot on (the
libraries' path turns the whole matrix into NaN). `envs.pusht.PushT` installs it for the GPU
platforms by default (`GPU_PLATFORMS`; there it made the bare env 1.44x faster, BENCHMARKS.md,
"Evaluation against the original env") and for the CPU as well with `unrolled_linalg=True`.

The registration is process-wide and lasts until `restore_lowerings()`; it changes only
programs lowered afterwards (`jax.clear_caches()` drops those compiled before). It uses JAX's
lowering table (`jax._src.interpreters.mlir`), so on a JAX whose table has another shape it
does nothing and returns False.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp

MAX_UNROLLED = 8
PLATFORMS = ("cpu", "cuda", "rocm")
GPU_PLATFORMS = ("cuda", "rocm")

_saved: dict[tuple[str, Any], Any] = {}  # (platform, primitive) -> previous table entry


def cholesky_unrolled(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor `(..., n, n) -> (..., n, n)` of a symmetric positive definite `a`.

    Reads the lower triangle only, as `lax.linalg.cholesky_p`; the upper triangle is 0.
    """
    n = a.shape[-1]
    factor = [[None] * n for _ in range(n)]
    for j in range(n):
        pivot = a[..., j, j]
        for k in range(j):
            pivot = pivot - factor[j][k] * factor[j][k]
        factor[j][j] = jnp.sqrt(pivot)
        inv = 1.0 / factor[j][j]
        for i in range(j + 1, n):
            s = a[..., i, j]
            for k in range(j):
                s = s - factor[i][k] * factor[j][k]
            factor[i][j] = s * inv
    zero = jnp.zeros_like(a[..., 0, 0])
    rows = [jnp.stack([factor[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)]
    return jnp.stack(rows, -2)


def triangular_solve_unrolled(
    a: jax.Array,
    b: jax.Array,
    *,
    left_side: bool,
    lower: bool,
    transpose_a: bool,
    conjugate_a: bool = False,
    unit_diagonal: bool = False,
) -> jax.Array:
    """`lax.linalg.triangular_solve_p` for real `a (..., m, m)`, `b (..., m, k)` (left side).

    Solves op(a) x = b (or x op(a) = b with `left_side=False`, b `(..., k, m)`) by forward or
    back substitution, reading only the triangle of `a` that `lower` names.
    """
    del conjugate_a  # real matrices only (the caller checks)
    if not left_side:  # x op(a) = b  <=>  op(a)^T x^T = b^T
        xt = triangular_solve_unrolled(
            a, jnp.swapaxes(b, -1, -2), left_side=True, lower=lower,
            transpose_a=not transpose_a, unit_diagonal=unit_diagonal,
        )
        return jnp.swapaxes(xt, -1, -2)
    m = a.shape[-1]

    def op(i: int, j: int) -> jax.Array:  # entry (i, j) of op(a)
        return a[..., j, i] if transpose_a else a[..., i, j]

    forward = lower != transpose_a  # op(a) is lower triangular
    x: list[jax.Array | None] = [None] * m
    for i in range(m) if forward else range(m - 1, -1, -1):
        s = b[..., i, :]
        for k in range(i) if forward else range(i + 1, m):
            s = s - op(i, k)[..., None] * x[k]
        x[i] = s if unit_diagonal else s / op(i, i)[..., None]
    return jnp.stack(x, -2)


def _small_real(aval: Any) -> bool:
    return aval.shape[-1] <= MAX_UNROLLED and jnp.issubdtype(aval.dtype, jnp.floating)


def _table() -> Any | None:
    try:
        from jax._src.interpreters import mlir
    except ImportError:
        return None
    if not hasattr(mlir, "_platform_specific_lowerings") or not hasattr(mlir, "_lowerings"):
        return None
    return mlir


def _primitives() -> tuple[Any, Any]:
    from jax._src.lax import linalg

    return linalg.cholesky_p, linalg.triangular_solve_p


def installed(platform: str = "cpu") -> bool:
    """Whether `install_unrolled_lowerings` rules are in place on `platform`."""
    return all((platform, prim) in _saved for prim in _primitives())


def in_force() -> bool:
    """Whether programs lowered now for JAX's default backend get the unrolled forms."""
    backend = jax.default_backend()
    platforms = GPU_PLATFORMS if backend == "gpu" else (backend,)
    return any(installed(p) for p in platforms)


def install_unrolled_lowerings(platforms: Sequence[str] = PLATFORMS) -> bool:
    """Lower tiny real Cholesky / triangular solves on `platforms` as unrolled arithmetic.

    Idempotent. Returns True when the rules are in place, False when this JAX's lowering
    table is not the one this module knows (nothing is changed then).
    """
    mlir = _table()
    if mlir is None:
        return False
    todo = []  # (platform, primitive, unrolled form, previous entry, rule to fall back on)
    for prim, unrolled in zip(_primitives(), (cholesky_unrolled, triangular_solve_unrolled)):
        for platform in platforms:
            if (platform, prim) in _saved:
                continue
            previous = mlir._platform_specific_lowerings[platform].get(prim)
            fallback = previous or mlir._lowerings.get(prim)
            if fallback is None or not hasattr(fallback, "rule"):
                return False  # checked for all before anything is registered
            todo.append((platform, prim, unrolled, previous, fallback.rule))
    for platform, prim, unrolled, previous, fallback in todo:
        _saved[(platform, prim)] = previous
        mlir.register_lowering(prim, _rule(mlir, unrolled, fallback), platform=platform)
    return True


def _rule(mlir: Any, unrolled: Any, fallback: Any) -> Any:
    lowered = mlir.lower_fun(unrolled, multiple_results=False)

    def rule(ctx: Any, *args: Any, **params: Any) -> Any:
        if _small_real(ctx.avals_in[0]):
            return lowered(ctx, *args, **params)
        return fallback(ctx, *args, **params)

    return rule


def _restore(keys: Sequence[tuple[str, Any]]) -> None:
    mlir = _table()
    for platform, prim in keys:
        previous = _saved.pop((platform, prim))
        table = mlir._platform_specific_lowerings[platform]
        if previous is None:
            table.pop(prim, None)
        else:
            table[prim] = previous


def restore_lowerings() -> None:
    """Put back the lowerings `install_unrolled_lowerings` replaced."""
    _restore(list(_saved))


@contextlib.contextmanager
def unrolled_lowerings(platforms: Sequence[str] = PLATFORMS) -> Iterator[bool]:
    """`install_unrolled_lowerings` for the duration of a block (tests: `platforms=("cpu",)`)."""
    before = set(_saved)
    ok = install_unrolled_lowerings(platforms)
    try:
        yield ok
    finally:
        _restore([key for key in _saved if key not in before])


__all__ = [
    "GPU_PLATFORMS",
    "MAX_UNROLLED",
    "PLATFORMS",
    "cholesky_unrolled",
    "in_force",
    "install_unrolled_lowerings",
    "installed",
    "restore_lowerings",
    "triangular_solve_unrolled",
    "unrolled_lowerings",
]
