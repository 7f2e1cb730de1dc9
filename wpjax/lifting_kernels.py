"""One-pass Pallas kernels for multi-level lifting with pointwise steps (the Haar wavelet).

XLA runs `wpjax.lifting`'s classical analysis as one fused loop per level: every level reads
the previous level's approximation back from memory, and XLA cannot fuse outputs of different
shapes (each level's details) into one kernel. So a 4-level analysis moves about twice the
bytes it must. When every lifting step's taps sit at offset 0 (Haar: predict ``o -= e``,
update ``e += o / 2``), a block of ``P = 2**levels`` samples holds everything its
coefficients need. These kernels read each block of `x` once and write all levels'
coefficients from registers (synthesis: the reverse), so a round trip runs at the speed of a
copy. Measured on an H100 (BENCHMARKS.md): 2.4x XLA's round trip at 1 GiB, within 1% of a
`y = -x` copy.

The kernels do XLA's operations in XLA's order, so the coefficients agree to float rounding
(where a compiler contracts a multiply-add differently; bit for bit in the benchmark's 1 GiB
float32 round trip on an H100). Gradients come
from orthogonality: the transform is an orthogonal linear map, so the vector-Jacobian product
of analysis is synthesis of the cotangent and vice versa (a `jax.custom_vjp`; forward-mode
`jvp` is not defined through the kernels).

Layout: ``x (B, T, C)`` is viewed as ``(B, T / P, P, C)`` (free), and each program handles a
tile of ``m`` blocks by ``cb`` channels; level ``l``'s details view as ``(B, T / P, P / 2**l,
C)``. On a CPU the kernels run in Pallas' interpreter (slow; for tests). They compile through
Pallas' Triton backend, which jax 0.11 deprecated; where a jax no longer has it, they go
through Pallas' default GPU backend, Mosaic GPU, which timed the same round trip within 1%
(H100, BENCHMARKS.md).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

try:  # Pallas' Triton backend (deprecated since jax 0.11); else its default, Mosaic GPU
    from jax.experimental.pallas import triton as pltriton
except ImportError:  # pragma: no cover - a jax without the Triton backend
    pltriton = None

# (target, coefficient) per lifting step: "o" does o += c * e, "e" does e += c * o
PointwiseSteps = tuple[tuple[str, float], ...]

# Samples per block (2**levels) the kernels take. A program's tile stays within _TILE elements
# whatever the block length (fewer blocks per program for longer blocks); timed at 16 (4 levels).
MAX_BLOCK = 256
_TILE = 16384  # elements per program (blocks x block length x channels); timed at 16 x 16 x 64
_DTYPES = (jnp.float32, jnp.bfloat16, jnp.float16)


def unsupported_reason(
    steps: Sequence[tuple[str, Sequence[tuple[int, float]]]],
    phase: int,
    orthogonal: bool,
    shape: tuple[int, ...],
    levels: int,
    dtype,
) -> str | None:
    """Why the kernels cannot run this transform (None when they can)."""
    if phase != 0 or any(k != 0 for _, taps in steps for k, _ in taps):
        return "the wavelet's lifting steps reach across blocks (only pointwise steps: haar)"
    if not orthogonal:
        return "the wavelet is not orthogonal (the kernels' gradient needs it)"
    t, c = shape[-2], shape[-1]
    if 2**levels > MAX_BLOCK:
        return f"2**levels = {2**levels} is over the kernels' block limit {MAX_BLOCK}"
    if t % 2**levels:
        return f"time length {t} is not divisible by 2**levels = {2**levels}"
    if c & (c - 1):
        return f"channels {c} is not a power of two (a Pallas/Triton tile constraint)"
    if jnp.dtype(dtype) not in [jnp.dtype(d) for d in _DTYPES]:
        return f"dtype {jnp.dtype(dtype)} is not one of float32, bfloat16, float16"
    return None


def pointwise(steps: Sequence[tuple[str, Sequence[tuple[int, float]]]]) -> PointwiseSteps:
    """Steps with all taps at offset 0, as (target, summed coefficient)."""
    return tuple((target, float(sum(c for _, c in taps))) for target, taps in steps)


def _lift_pair(e, o, steps: PointwiseSteps, inverse: bool):
    sign = -1.0 if inverse else 1.0
    for target, c in reversed(steps) if inverse else steps:
        if target == "o":
            o = o + sign * c * e
        else:
            e = e + sign * c * o
    return e, o


def _tiles(t: int, c: int, levels: int) -> tuple[int, int, int]:
    """(block length P, blocks per program m, channels per program cb), all powers of two."""
    p = 2**levels
    cb = min(c, 64)
    nb = t // p
    m = 1
    while m < 16 and nb % (2 * m) == 0 and p * 2 * m * cb <= _TILE:
        m *= 2
    return p, m, cb


def _call(kernel, ins, out_shapes, block_rows, m, cb, grid, interpret):
    spec = lambda rows: pl.BlockSpec((None, m, rows, cb), lambda i, j, k: (i, j, 0, k))  # noqa: E731
    return pl.pallas_call(
        kernel,
        out_shape=out_shapes,
        grid=grid,
        in_specs=[spec(r) for r in block_rows[0]],
        out_specs=[spec(r) for r in block_rows[1]],
        interpret=interpret,
        compiler_params=(
            None if interpret or pltriton is None
            else pltriton.CompilerParams(num_warps=4, num_stages=1)
        ),
    )(*ins)


def _analyze(x, steps, scale_e, scale_o, levels, interpret):
    *lead, t, c = x.shape
    b = math.prod(lead)
    p, m, cb = _tiles(t, c, levels)
    nb = t // p

    def kernel(x_ref, *outs):
        s = [x_ref[:, i, :] for i in range(p)]
        for lvl in range(levels):
            pairs = [_lift_pair(s[2 * j], s[2 * j + 1], steps, False) for j in range(len(s) // 2)]
            for j, (_, o) in enumerate(pairs):
                outs[lvl][:, j, :] = (o * scale_o).astype(outs[lvl].dtype)
            s = [e * scale_e for e, _ in pairs]
        outs[levels][:, 0, :] = s[0].astype(outs[levels].dtype)

    rows = [p >> (lvl + 1) for lvl in range(levels)] + [1]
    outs = _call(
        kernel, [x.reshape(b, nb, p, c)],
        [jax.ShapeDtypeStruct((b, nb, r, c), x.dtype) for r in rows],
        ([p], rows), m, cb, (b, nb // m, c // cb), interpret,
    )
    details = tuple(o.reshape(*lead, t >> (lvl + 1), c) for lvl, o in enumerate(outs[:-1]))
    return outs[-1].reshape(*lead, t >> levels, c), details


def _synthesize(approx, details, steps, scale_e, scale_o, interpret):
    levels = len(details)
    *lead, nb, c = approx.shape
    b = math.prod(lead)
    p = 2**levels
    t = nb * p
    _, m, cb = _tiles(t, c, levels)
    rows = [p >> (lvl + 1) for lvl in range(levels)] + [1]
    ins = [d.reshape(b, nb, r, c) for d, r in zip(details, rows)] + [approx.reshape(b, nb, 1, c)]

    def kernel(*refs):
        *d_refs, a_ref, x_ref = refs
        s = [a_ref[:, 0, :]]
        for lvl in reversed(range(levels)):
            nxt = []
            for j, ej in enumerate(s):
                e, o = _lift_pair(ej / scale_e, d_refs[lvl][:, j, :] / scale_o, steps, True)
                nxt += [e, o]
            s = nxt
        for i, v in enumerate(s):
            x_ref[:, i, :] = v.astype(x_ref.dtype)

    (x,) = _call(
        kernel, ins, [jax.ShapeDtypeStruct((b, nb, p, c), approx.dtype)], (rows, [p]),
        m, cb, (b, nb // m, c // cb), interpret,
    )
    return x.reshape(*lead, t, c)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3, 4, 5))
def _analyze_op(x, steps, scale_e, scale_o, levels, interpret):
    return _analyze(x, steps, scale_e, scale_o, levels, interpret)


def _analyze_fwd(x, steps, scale_e, scale_o, levels, interpret):
    return _analyze(x, steps, scale_e, scale_o, levels, interpret), None


def _analyze_bwd(steps, scale_e, scale_o, levels, interpret, _, ct):
    approx, details = ct
    return (_synthesize(approx, tuple(details), steps, scale_e, scale_o, interpret),)


_analyze_op.defvjp(_analyze_fwd, _analyze_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5, 6))
def _synthesize_op(approx, details, steps, scale_e, scale_o, levels, interpret):
    return _synthesize(approx, tuple(details), steps, scale_e, scale_o, interpret)


def _synthesize_fwd(approx, details, steps, scale_e, scale_o, levels, interpret):
    return _synthesize(approx, tuple(details), steps, scale_e, scale_o, interpret), None


def _synthesize_bwd(steps, scale_e, scale_o, levels, interpret, _, ct):
    return _analyze(ct, steps, scale_e, scale_o, levels, interpret)


_synthesize_op.defvjp(_synthesize_fwd, _synthesize_bwd)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5))
def analyze(
    x: jax.Array, steps: PointwiseSteps, scale_e: float, scale_o: float, levels: int,
    interpret: bool,
) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """`(approx (..., T / 2**L, C), details)` of `x (..., T, C)`, finest details first:
    `levels` levels of the pointwise lifting `steps` (see `pointwise`), then the scales.
    The caller checks `unsupported_reason` first."""
    return _analyze_op(x, steps, scale_e, scale_o, levels, interpret)


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5))
def synthesize(
    approx: jax.Array, details: tuple[jax.Array, ...], steps: PointwiseSteps, scale_e: float,
    scale_o: float, interpret: bool,
) -> jax.Array:
    """Inverse of `analyze`: `approx (..., T / 2**L, C)` and `details` -> `x (..., T, C)`."""
    details = tuple(details)
    return _synthesize_op(approx, details, steps, scale_e, scale_o, len(details), interpret)
