"""One-pass Pallas kernels for multi-level classical lifting (Haar and db2).

XLA runs `wpjax.lifting`'s classical analysis as one fused loop per level: every level reads
the previous level's approximation back from memory, and XLA cannot fuse outputs of different
shapes (each level's details) into one kernel. So a 4-level analysis moves about twice the
bytes it must. These kernels read the signal once and write every level's coefficients from
registers (synthesis: the reverse). Two kinds:

* **Block kernels** (Haar: every lifting step's taps at offset 0). A block of
  ``P = 2**levels`` samples holds everything its coefficients need, so each program lifts
  whole blocks. Layout: ``x (B, T, C)`` viewed as ``(B, T / P, P, C)`` (free), a program per
  tile of ``m`` blocks by ``cb`` channels. Measured (BENCHMARKS.md): 2.4x XLA's round trip
  at 1 GiB on an H100, within 1% of a ``y = -x`` copy (96% of it on an H200).
* **Halo kernels** (db2, periodization: taps reach neighbouring samples). Each program lifts
  runs of ``Q`` samples (64 by default) and recomputes the few samples around a run that its
  coefficients also need: the halo, which grows with the level (db2, 4 levels: the 31
  samples before a run and the 15 after it). The transform is evaluated on the periodic
  extension of the signal, so the circular boundary is only a modulo in the load addresses.
  The lifting graph of a run is built at trace time, memoised, and emitted in the order in
  which its outputs' inputs arrive, so only a few rows per level are live at once. The graph
  is unrolled, so compile time grows with the run: on an H200 host a 4-level db2 analysis
  compiled in 8-10 s at 64 samples and 27 s at 128, which is why runs stay at 64. Measured on
  an H200 (BENCHMARKS.md): the 1 GiB round trip 2.9x XLA's, 83% of a copy (2.55x and 85%
  on an H100). Needs Pallas' Triton backend (its loads gather rows by address).

Both do XLA's operations in XLA's order, so float32 coefficients agree to float rounding
(where a compiler contracts a multiply-add differently). 16-bit inputs are lifted in float32
and rounded once, when stored: the float32 path's coefficients, rounded (XLA's 16-bit path
rounds after every step, so it differs from them by an ulp here and there).

Each transform is a linear JAX primitive (`analyze_p`, `synthesize_p`), so `jit`, `vmap`,
`jvp`, `grad` and their compositions all pass through the kernels. The transform is an
orthogonal linear map: its JVP applies it to the tangent, and its transpose (the VJP) is the
inverse transform, so analysis and synthesis are each other's gradient kernels.

On a CPU the kernels run in Pallas' interpreter (slow; for tests). They compile through
Pallas' Triton backend, which jax 0.11 deprecated; where a jax no longer has it, the block
kernels go through Pallas' default GPU backend, Mosaic GPU (timed within 1% on an H100), and
the halo kernels are not offered.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

try:  # Pallas' Triton backend (deprecated since jax 0.11); else its default, Mosaic GPU
    from jax.experimental.pallas import triton as pltriton
except ImportError:  # pragma: no cover - a jax without the Triton backend
    pltriton = None

# A lifting step: (target, ((offset, coefficient), ...)); "o" does o[n] += sum c e[n + k],
# "e" does e[n] += sum c o[n + k] (`wpjax.lifting.LiftingScheme.steps`)
Steps = tuple[tuple[str, tuple[tuple[int, float], ...]], ...]
# (steps, phase, scale_e, scale_o): a `LiftingScheme` without its name
Spec = tuple[Steps, int, float, float]

# Most samples per block (2**levels) the kernels take. A block kernel's tile stays within _TILE
# elements whatever the block length (fewer blocks per program for longer blocks); timed at
# 16 (4 levels).
MAX_BLOCK = 256
_TILE = 16384  # elements per program (blocks x block length x channels); timed at 16 x 16 x 64
_DTYPES = (jnp.float32, jnp.bfloat16, jnp.float16)
# Halo kernels: samples per run (longer runs recompute less halo but compile much longer), and
# lanes (runs x channels) per row of a program, two per thread at _HALO_WARPS warps. Timed on
# an H200 for a 4-level db2 of (1024, 4096, 64) float32 against runs of 16-128 samples, 64-512
# lanes and 2-8 warps (BENCHMARKS.md, "Lifting transforms").
HALO_RUN = 64
HALO_LANES = 256
_HALO_WARPS = 4
# The halo (and the unrolled program) grows as 2**levels: db2 at 4 levels compiled in 8-10 s,
# and a program of 1.6x its size (4 levels, runs of 128) in 27 s, so deeper transforms, which
# would take minutes, stay on the XLA path.
HALO_MAX_LEVELS = 5
# kernel="auto" takes the halo kernels from this many elements (16 MiB of float32) up: below
# it the XLA path runs in microseconds and compiles in about a second, against the kernels'
# 8-10 s (4 levels; more for 5). kernel="pallas" takes them at any size.
HALO_AUTO_MIN_SIZE = 2**22


def is_pointwise(steps: Steps, phase: int) -> bool:
    """Whether every tap sits at offset 0 with phase 0 (the block kernels' case: Haar)."""
    return phase == 0 and all(k == 0 for _, taps in steps for k, _ in taps)


def unsupported_reason(
    spec: Spec, orthogonal: bool, mode: str, shape: tuple[int, ...], levels: int, dtype
) -> str | None:
    """Why the kernels cannot run this transform (None when they can)."""
    steps, phase = spec[0], spec[1]
    pointwise = is_pointwise(steps, phase)
    if not orthogonal:
        return "the wavelet is not orthogonal (the kernels' gradient needs it)"
    if not pointwise and mode != "periodization":
        return f"mode {mode!r}: the halo kernels (taps across samples) run periodization only"
    if not pointwise and levels > HALO_MAX_LEVELS:
        return (f"levels = {levels}: the halo kernels take at most {HALO_MAX_LEVELS} (deeper "
                "ones would take minutes to compile)")
    if not pointwise and pltriton is None and jax.default_backend() == "gpu":
        return "the halo kernels need Pallas' Triton backend, which this jax lacks"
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


def _compiler_params(interpret: bool, num_warps: int):
    if interpret or pltriton is None:
        return None
    return pltriton.CompilerParams(num_warps=num_warps, num_stages=1)


def _load(ref, *index) -> jax.Array:
    """A row of `ref` in float32: 16-bit inputs are lifted in float32 and rounded once, when
    stored (more accurate than rounding every step; jax 0.10's Pallas Triton lowering also
    has no 16-bit division)."""
    return ref[index].astype(jnp.float32)


# --------------------------------------------------------------------------------------------
# Block kernels (pointwise steps)
# --------------------------------------------------------------------------------------------


def _lift_pair(e, o, steps: Steps, inverse: bool):
    for target, taps in reversed(steps) if inverse else steps:
        c = float(sum(ck for _, ck in taps))
        if target == "o":
            o = o - c * e if inverse else o + c * e
        else:
            e = e - c * o if inverse else e + c * o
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


def _call_blocks(kernel, ins, out_shapes, block_rows, m, cb, grid, interpret):
    spec = lambda rows: pl.BlockSpec((None, m, rows, cb), lambda i, j, k: (i, j, 0, k))  # noqa: E731
    return pl.pallas_call(
        kernel,
        out_shape=out_shapes,
        grid=grid,
        in_specs=[spec(r) for r in block_rows[0]],
        out_specs=[spec(r) for r in block_rows[1]],
        interpret=interpret,
        compiler_params=_compiler_params(interpret, 4),
    )(*ins)


def _analyze_blocks(x, spec: Spec, levels, interpret):
    steps, _, scale_e, scale_o = spec
    *lead, t, c = x.shape
    b = math.prod(lead)
    p, m, cb = _tiles(t, c, levels)
    nb = t // p

    def kernel(x_ref, *outs):
        s = [_load(x_ref, slice(None), i, slice(None)) for i in range(p)]
        for lvl in range(levels):
            pairs = [_lift_pair(s[2 * j], s[2 * j + 1], steps, False) for j in range(len(s) // 2)]
            for j, (_, o) in enumerate(pairs):
                outs[lvl][:, j, :] = (o * scale_o).astype(outs[lvl].dtype)
            s = [e * scale_e for e, _ in pairs]
        outs[levels][:, 0, :] = s[0].astype(outs[levels].dtype)

    rows = [p >> (lvl + 1) for lvl in range(levels)] + [1]
    outs = _call_blocks(
        kernel, [x.reshape(b, nb, p, c)],
        [jax.ShapeDtypeStruct((b, nb, r, c), x.dtype) for r in rows],
        ([p], rows), m, cb, (b, nb // m, c // cb), interpret,
    )
    details = tuple(o.reshape(*lead, t >> (lvl + 1), c) for lvl, o in enumerate(outs[:-1]))
    return outs[-1].reshape(*lead, t >> levels, c), details


def _synthesize_blocks(approx, details, spec: Spec, interpret):
    steps, _, scale_e, scale_o = spec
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
        s = [_load(a_ref, slice(None), 0, slice(None))]
        for lvl in reversed(range(levels)):
            nxt = []
            for j, ej in enumerate(s):
                d = _load(d_refs[lvl], slice(None), j, slice(None))
                e, o = _lift_pair(ej / scale_e, d / scale_o, steps, True)
                nxt += [e, o]
            s = nxt
        for i, v in enumerate(s):
            x_ref[:, i, :] = v.astype(x_ref.dtype)

    (x,) = _call_blocks(
        kernel, ins, [jax.ShapeDtypeStruct((b, nb, p, c), approx.dtype)], (rows, [p]),
        m, cb, (b, nb // m, c // cb), interpret,
    )
    return x.reshape(*lead, t, c)


# --------------------------------------------------------------------------------------------
# Halo kernels (taps across samples, periodization)
# --------------------------------------------------------------------------------------------


class _Rows:
    """A run's values as rows of the kernel (arrays), combined as XLA's path combines them."""

    def __init__(self, load: Callable[[int, int], jax.Array]):
        self.load = load

    @staticmethod
    def lift(target, terms, inverse: bool):
        delta = None
        for c, v in terms:  # sum(c * src) in the taps' order, as `lifting._lift_windows`
            delta = c * v if delta is None else delta + c * v
        return target - delta if inverse else target + delta

    @staticmethod
    def scale(v, c: float, inverse: bool):
        return v / c if inverse else v * c


class _Reach:
    """The same graph on ints: a value is the latest input sample it depends on."""

    def __init__(self, position: Callable[[int, int], int]):
        self.load = position

    @staticmethod
    def lift(target, terms, inverse: bool):
        return max(target, *(v for _, v in terms))

    @staticmethod
    def scale(v, c: float, inverse: bool):
        return v


def _analysis_graph(spec: Spec, levels: int, ops) -> Callable[[int, int], object]:
    """`coefficient(l, n)` of one run: level l's detail n (l < levels) or the approx n
    (l == levels), run-relative indices, built on demand from `ops.load(0, t)` (the signal)."""
    steps, phase, scale_e, scale_o = spec
    other = {"e": "o", "o": "e"}

    def signal(lvl: int, t: int):
        return ops.load(0, t) if lvl == 0 else approx(lvl - 1, t)

    @functools.cache  # one cache per graph: each value is built once
    def approx(lvl: int, n: int):
        return ops.scale(stream(lvl, "e", len(steps), n), scale_e, False)

    @functools.cache
    def stream(lvl: int, s: str, j: int, n: int):  # stream s of level lvl after j steps
        if j == 0:
            return signal(lvl, 2 * n - phase + (s == "o"))
        target, taps = steps[j - 1]
        if target != s:
            return stream(lvl, s, j - 1, n)
        terms = [(c, stream(lvl, other[s], j - 1, n + k)) for k, c in taps]
        return ops.lift(stream(lvl, s, j - 1, n), terms, False)

    def coefficient(lvl: int, n: int):
        if lvl == levels:
            return approx(levels - 1, n)
        return ops.scale(stream(lvl, "o", len(steps), n), scale_o, False)

    return coefficient


def _synthesis_graph(spec: Spec, levels: int, ops) -> Callable[[int], object]:
    """`sample(t)` of one run's signal, from `ops.load(l, n)` (level l's detail n for
    l < levels, the approx n for l == levels)."""
    steps, phase, scale_e, scale_o = spec
    other = {"e": "o", "o": "e"}

    def signal(lvl: int, t: int):  # s[t] = s'[t + phase], s'[2n] = e[n], s'[2n + 1] = o[n]
        if lvl == levels:
            return ops.load(levels, t)
        u = t + phase
        return stream(lvl, "e" if u % 2 == 0 else "o", 0, u // 2)

    @functools.cache
    def stream(lvl: int, s: str, j: int, n: int):  # stream s of level lvl before step j + 1
        if j == len(steps):
            coeff = signal(lvl + 1, n) if s == "e" else ops.load(lvl, n)
            return ops.scale(coeff, scale_e if s == "e" else scale_o, True)
        target, taps = steps[j]
        if target != s:
            return stream(lvl, s, j + 1, n)
        terms = [(c, stream(lvl, other[s], j + 1, n + k)) for k, c in taps]
        return ops.lift(stream(lvl, s, j + 1, n), terms, True)

    return lambda t: signal(0, t)


def _level_scale(lvl: int, levels: int) -> int:
    """Input samples per coefficient of level `lvl` (details; `levels`: the approx)."""
    return 2 ** min(lvl + 1, levels)


def _analysis_order(spec: Spec, levels: int, q: int) -> list[tuple[int, int]]:
    """A run's outputs (level, index) in the order their last input arrives."""
    reach = _analysis_graph(spec, levels, _Reach(lambda _, t: t))
    outs = [(lvl, n) for lvl in range(levels + 1) for n in range(q // _level_scale(lvl, levels))]
    return sorted(outs, key=lambda o: (reach(*o), o[0]))


def _synthesis_order(spec: Spec, levels: int, q: int) -> list[int]:
    """A run's samples in the order their last coefficient arrives (in signal time)."""
    reach = _synthesis_graph(spec, levels, _Reach(lambda lvl, n: _level_scale(lvl, levels) * n))
    return sorted(range(q), key=lambda t: (reach(t), t))


def halo_tiles(b: int, t: int, c: int, levels: int, run: int = HALO_RUN,
               lanes: int = HALO_LANES) -> tuple[int, int, int]:
    """(run length Q, runs per program m, channels per program cb): Q is the longest multiple
    of 2**levels up to `run` that divides T (not necessarily a power of two: runs are rows of
    the program, not a tile dimension); m and cb are powers of two, m divides the B * T / Q
    runs."""
    p = 2**levels
    q = max(k for k in range(p, min(t, max(run, p)) + 1, p) if t % k == 0)
    cb = min(c, lanes)
    runs = b * (t // q)
    m = 1
    while 2 * m * cb <= lanes and runs % (2 * m) == 0:
        m *= 2
    return q, m, cb


def _halo_call(kernel, ins, out_shapes, grid, interpret, warps):
    return pl.pallas_call(
        kernel, out_shape=out_shapes, grid=grid, interpret=interpret,
        compiler_params=_compiler_params(interpret, warps),
    )(*ins)


def _run_indexing(t: int, q: int, m: int, cb: int):
    """Per program: its run ids ``g`` (m,), its channel slice, and ``address(length,
    run_len, n)``: the row of each run's index n (modulo the period `length`) in a level's
    (B * length, C) array, whose runs hold `run_len` coefficients each."""
    per_row = t // q
    g = pl.program_id(0) * m + lax.broadcasted_iota(jnp.int32, (m,), 0)
    c0 = pl.program_id(1) * cb
    batch, run = lax.div(g, per_row), lax.rem(g, per_row)

    def address(length: int, run_len: int, n: int):  # row of index n (mod length) of run g
        return batch * length + lax.rem(run * run_len + n % length, length)

    return g, pl.ds(c0, cb), address


def _halo_analyze(x, spec: Spec, levels, interpret, run=HALO_RUN, lanes=HALO_LANES,
                  warps=_HALO_WARPS):
    *lead, t, c = x.shape
    b = math.prod(lead)
    q, m, cb = halo_tiles(b, t, c, levels, run, lanes)
    lens = [t // _level_scale(lvl, levels) for lvl in range(levels + 1)]
    order = _analysis_order(spec, levels, q)

    def kernel(x_ref, *out_refs):
        g, chans, address = _run_indexing(t, q, m, cb)
        coefficient = _analysis_graph(
            spec, levels, _Rows(lambda _, i: _load(x_ref, address(t, q, i), chans))
        )
        for lvl, n in order:
            q_l = q // _level_scale(lvl, levels)
            out_refs[lvl][g * q_l + n, chans] = coefficient(lvl, n).astype(x.dtype)

    outs = _halo_call(
        kernel, [x.reshape(b * t, c)],
        [jax.ShapeDtypeStruct((b * n, c), x.dtype) for n in lens],
        (b * t // (q * m), c // cb), interpret, warps,
    )
    outs = [o.reshape(*lead, n, c) for o, n in zip(outs, lens)]
    return outs[-1], tuple(outs[:-1])


def _halo_synthesize(approx, details, spec: Spec, interpret, run=HALO_RUN, lanes=HALO_LANES,
                     warps=_HALO_WARPS):
    levels = len(details)
    *lead, n_top, c = approx.shape
    b = math.prod(lead)
    t = n_top * 2**levels
    q, m, cb = halo_tiles(b, t, c, levels, run, lanes)
    coeffs = list(details) + [approx]
    lens = [t // _level_scale(lvl, levels) for lvl in range(levels + 1)]
    order = _synthesis_order(spec, levels, q)

    def kernel(*refs):
        *c_refs, x_ref = refs
        g, chans, address = _run_indexing(t, q, m, cb)

        def load(lvl: int, n: int):
            return _load(c_refs[lvl], address(lens[lvl], q // _level_scale(lvl, levels), n), chans)

        sample = _synthesis_graph(spec, levels, _Rows(load))
        for i in order:
            x_ref[g * q + i, chans] = sample(i).astype(x_ref.dtype)

    (x,) = _halo_call(
        kernel, [a.reshape(b * n, c) for a, n in zip(coeffs, lens)],
        [jax.ShapeDtypeStruct((b * t, c), approx.dtype)],
        (b * t // (q * m), c // cb), interpret, warps,
    )
    return x.reshape(*lead, t, c)


# --------------------------------------------------------------------------------------------
# Primitives: jit, vmap, jvp, grad and their compositions
# --------------------------------------------------------------------------------------------
# Each transform is a linear JAX primitive lowered to its Pallas kernel. The transform is an
# orthogonal linear map, so its JVP applies it to the tangent and its transpose is the inverse
# transform (analysis <-> synthesis); under vmap the kernels take the batch as one more
# leading dimension.


analyze_p = Primitive("wpjax_lifting_analyze")
analyze_p.multiple_results = True
synthesize_p = Primitive("wpjax_lifting_synthesize")


def _analyze_impl(x, *, spec, levels, interpret):
    fn = _analyze_blocks if is_pointwise(spec[0], spec[1]) else _halo_analyze
    approx, details = fn(x, spec, levels, interpret)
    return [approx, *details]


def _analyze_abstract(x, *, spec, levels, interpret):
    *lead, t, c = x.shape
    lengths = [t >> levels] + [t >> (lvl + 1) for lvl in range(levels)]
    return [x.update(shape=(*lead, n, c)) for n in lengths]


def _analyze_batch(args, dims, *, spec, levels, interpret):
    x = batching.bdim_at_front(args[0], dims[0], args[0].shape[dims[0]])
    return analyze_p.bind(x, spec=spec, levels=levels, interpret=interpret), [0] * (levels + 1)


def _analyze_transpose(cts, x, *, spec, levels, interpret):
    cts = [ad.instantiate_zeros(ct) for ct in cts]
    return [synthesize_p.bind(*cts, spec=spec, interpret=interpret)]


def _synthesize_impl(approx, *details, spec, interpret):
    fn = _synthesize_blocks if is_pointwise(spec[0], spec[1]) else _halo_synthesize
    return fn(approx, tuple(details), spec, interpret)


def _synthesize_abstract(approx, *details, spec, interpret):
    *lead, n, c = approx.shape
    return approx.update(shape=(*lead, n << len(details), c))


def _synthesize_batch(args, dims, *, spec, interpret):
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    args = [batching.bdim_at_front(a, d, size) for a, d in zip(args, dims)]
    return synthesize_p.bind(*args, spec=spec, interpret=interpret), 0


def _synthesize_transpose(ct, *args, spec, interpret):
    return analyze_p.bind(
        ad.instantiate_zeros(ct), spec=spec, levels=len(args) - 1, interpret=interpret
    )


for _p, _impl, _abstract, _batch, _transpose, _multiple in [
    (analyze_p, _analyze_impl, _analyze_abstract, _analyze_batch, _analyze_transpose, True),
    (synthesize_p, _synthesize_impl, _synthesize_abstract, _synthesize_batch,
     _synthesize_transpose, False),
]:
    _p.def_impl(_impl)
    _p.def_abstract_eval(_abstract)
    mlir.register_lowering(_p, mlir.lower_fun(_impl, multiple_results=_multiple))
    batching.primitive_batchers[_p] = _batch
    ad.deflinear2(_p, _transpose)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def analyze(
    x: jax.Array, spec: Spec, levels: int, interpret: bool
) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """`(approx (..., T / 2**L, C), details)` of `x (..., T, C)`, finest details first:
    `levels` periodization levels of the lifting `spec` ``(steps, phase, scale_e, scale_o)``.
    The caller checks `unsupported_reason` first."""
    approx, *details = analyze_p.bind(x, spec=spec, levels=levels, interpret=interpret)
    return approx, tuple(details)


@functools.partial(jax.jit, static_argnums=(2, 3))
def synthesize(
    approx: jax.Array, details: Sequence[jax.Array], spec: Spec, interpret: bool
) -> jax.Array:
    """Inverse of `analyze`: `approx (..., T / 2**L, C)` and `details` -> `x (..., T, C)`."""
    return synthesize_p.bind(approx, *details, spec=spec, interpret=interpret)
