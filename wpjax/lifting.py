"""Lifting-scheme wavelet transforms on `(..., time, channels)` arrays, pure and jit-compiled.

Three families share one entry point, `analyze` / `synthesize`. Coefficients record the
transform they came from (static pytree metadata: classical `Coeffs` their wavelet, mode,
length and levels; `RedundantCoeffs` their lifting kind, dilations and causality), so
``synthesize(coeffs)`` needs nothing else (a learned lifting also needs its params) and an
explicit argument that disagrees with the record raises. `mra` returns per-band
reconstructions that sum to the signal (a multiresolution analysis, for plots and notebooks).

* **Classical, decimated, multi-level** (`analyze(x, "db2", levels=3, mode=...)`): Haar, db2
  (Daubechies–Sweldens factorisation), CDF 5/3 and CDF 9/7 as lifting steps on the even/odd
  polyphase streams. Modes:

  - ``"periodization"``: circular boundary; length must be divisible by ``2**levels``. Equals
    PyWavelets' ``wavedec(mode="periodization")`` for Haar and db2 at every level: the
    approximations exactly, the details up to the sign and one-coefficient circular shift
    given by `pywt_convention`.
  - ``"causal"``: zero history before t=0 and each level's input delayed by ``2*lookahead``
    samples (the wavelet's lookahead in blocks), so coefficient ``n`` of level ``l`` depends
    only on samples ``< 2**l * (n + 1)``. A level whose input length is odd is padded with one
    zero at the end. Lengths therefore grow by ``lookahead`` per level (0 for Haar).

* **Learnable redundant lifting** (the paper's; `init` then `analyze(x, params)`): no
  downsampling, the splitter copies the smooth stream to ``even`` and ``odd``, P and U are stacks
  of causal dilated convolutions (``jax.lax.conv_general_dilated``, left padding only), every
  stream keeps length T, and `synthesize` with the same P/U and a plain merge is exact.

* **Fixed redundant lifting** (`fixed("haar" | "db2", levels)`): non-learnable P/U with the same
  interface, for the paper's learnable-vs-Haar/DB2 ablation; `fixed_level*` expose one level
  for networks that run their own splitters (``wpjax.nn.wavelet``).

Everything works under `jit`, `vmap` and `grad` and keeps the input dtype.

On a GPU, classical Haar (either mode) and db2 (periodization) run as one-pass Pallas kernels
(`wpjax.lifting_kernels`) where the length is divisible by ``2**levels`` (at most 256; db2 at
most 5 levels, and from 2**22 elements up under ``"auto"``, since its kernels take seconds to
compile) and the channels are a power of two: the same coefficients (to float rounding), at
83-98% of a copy's speed instead of one pass per level, under every transform (jvp
included). ``kernel="xla"`` forces the fused-XLA path, ``kernel="pallas"`` the kernels (on a
CPU through Pallas' interpreter). ``"auto"`` follows `jax.default_backend()`: for arrays
placed on another platform than the default one, pass ``kernel="xla"``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
from collections.abc import Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from wpjax import lifting_kernels
from wpjax.checks import check_finite, check_floating, check_rank

Mode = Literal["periodization", "causal"]
MODES = ("periodization", "causal")
Kernel = Literal["auto", "xla", "pallas"]
KERNELS = ("auto", "xla", "pallas")
_LAYOUT = "(..., time, channels)"


def _int_arg(name: str, value: Any, minimum: int = 1) -> int:
    """`value` as a Python int >= `minimum`: Python and NumPy integers pass, bools and floats
    are refused (``levels=True`` would otherwise be one level)."""
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be an int >= {minimum}, got the bool {value!r}")
    try:
        out = operator.index(value)
    except TypeError:
        raise TypeError(
            f"{name} must be an int >= {minimum}, got {value!r} ({type(value).__name__})"
        ) from None
    if out < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {out}")
    return out


# --------------------------------------------------------------------------------------------
# Convolution primitive
# --------------------------------------------------------------------------------------------


CONV_IMPLS = ("conv", "matmul")


def causal_conv1d(
    x: jax.Array, kernel: jax.Array, *, dilation: int = 1, causal: bool = True,
    impl: str = "conv",
) -> jax.Array:
    """Dilated 1-D convolution along time: `(..., T, C_in) x (K, C_in, C_out) -> (..., T, C_out)`.

    `causal=True` pads (K-1)*dilation zeros on the left only, so output t depends on inputs
    <= t (WaveNet). `causal=False` pads symmetrically ("same"), the paper's non-causal ablation.
    Kernel tap `K-1` multiplies the current sample, tap `K-1-j` the sample `j*dilation` back.

    `impl="conv"` is one `lax.conv_general_dilated`; `impl="matmul"` computes the same sum as
    one matrix product of the K shifted copies of x, concatenated on channels (T, K*C_in), with
    the kernel reshaped to (K*C_in, C_out). The two agree to float rounding. The matmul form
    stays a plain (batched) matmul under `vmap` over kernels (seeds vmapped in training), where
    XLA turns a convolution with a batched kernel into a grouped convolution.
    """
    check_rank("x", x, 2, _LAYOUT)
    if kernel.ndim != 3 or kernel.shape[1] != x.shape[-1]:
        raise ValueError(
            f"kernel must have shape (kernel_size, C_in={x.shape[-1]}, C_out), got {kernel.shape}"
        )
    if dilation < 1:
        raise ValueError(f"dilation must be >= 1, got {dilation}")
    if impl not in CONV_IMPLS:
        raise ValueError(f"impl must be one of {CONV_IMPLS}, got {impl!r}")
    k = kernel.shape[0]
    span = (k - 1) * dilation
    pad = (span, 0) if causal else (span // 2, span - span // 2)
    kernel = kernel.astype(x.dtype)
    if impl == "matmul":
        t = x.shape[-2]
        xp = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [pad, (0, 0)])
        cols = jnp.concatenate(
            [jax.lax.slice_in_dim(xp, j * dilation, j * dilation + t, axis=-2) for j in range(k)],
            axis=-1,
        )
        return cols @ kernel.reshape(k * kernel.shape[1], kernel.shape[2])
    lead = x.shape[:-2]
    xb = x.reshape((-1,) + x.shape[-2:])
    y = jax.lax.conv_general_dilated(
        xb,
        kernel,
        window_strides=(1,),
        padding=(pad,),
        rhs_dilation=(dilation,),
        dimension_numbers=("NWC", "WIO", "NWC"),
    )
    return y.reshape(lead + y.shape[-2:])


# --------------------------------------------------------------------------------------------
# Classical lifting schemes
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LiftingScheme:
    """A wavelet as lifting steps on polyphase streams e[n] = x[2n], o[n] = x[2n+1].

    Each step is ``(target, taps)``: target "o" (predict) does ``o[n] += sum_k c_k e[n+k]``,
    target "e" (update) does ``e[n] += sum_k c_k o[n+k]``. Then ``s = scale_e * e``,
    ``d = scale_o * o``.
    """

    name: str
    steps: tuple[tuple[str, tuple[tuple[int, float], ...]], ...]
    scale_e: float
    scale_o: float
    orthogonal: bool
    phase: int = 0  # e[n] = x[2n - phase]: 1 aligns db2 with pywt's filter phase

    def __post_init__(self) -> None:
        if self.phase not in (0, 1):
            raise ValueError(f"phase must be 0 or 1, got {self.phase!r}")

    @property
    def lookahead(self) -> int:
        """Blocks of future input a coefficient depends on (0 = already causal)."""
        late = {"e": 0, "o": 0}
        for target, taps in self.steps:
            source = "e" if target == "o" else "o"
            late[target] = max(late[target], max(k + late[source] for k, _ in taps))
        return max(late.values())


_S3, _R2 = math.sqrt(3.0), math.sqrt(2.0)
# CDF 9/7 lifting constants (Daubechies & Sweldens 1998, section 7.8).
_A97, _B97, _G97, _D97, _Z97 = (
    -1.586134342059924,
    -0.052980118572961,
    0.882911075530934,
    0.443506852043971,
    1.149604398860241,
)

WAVELETS: dict[str, LiftingScheme] = {
    "haar": LiftingScheme(
        "haar", (("o", ((0, -1.0),)), ("e", ((0, 0.5),))), _R2, 1.0 / _R2, True
    ),
    # Daubechies & Sweldens (1998), section 7.2: update, predict, update, scale.
    "db2": LiftingScheme(
        "db2",
        (
            ("e", ((0, _S3),)),
            ("o", ((0, -_S3 / 4.0), (-1, -(_S3 - 2.0) / 4.0))),
            ("e", ((1, -1.0),)),
        ),
        (_S3 - 1.0) / _R2,
        (_S3 + 1.0) / _R2,
        True,
        phase=1,
    ),
    # LeGall 5/3 (JPEG 2000 reversible filter, unnormalised).
    "cdf53": LiftingScheme(
        "cdf53", (("o", ((0, -0.5), (1, -0.5))), ("e", ((-1, 0.25), (0, 0.25)))), 1.0, 1.0, False
    ),
    # CDF 9/7 (JPEG 2000 irreversible filter).
    "cdf97": LiftingScheme(
        "cdf97",
        (
            ("o", ((0, _A97), (1, _A97))),
            ("e", ((-1, _B97), (0, _B97))),
            ("o", ((0, _G97), (1, _G97))),
            ("e", ((-1, _D97), (0, _D97))),
        ),
        _Z97,
        1.0 / _Z97,
        False,
    ),
}


def _scheme(wavelet: str) -> LiftingScheme:
    if not isinstance(wavelet, str) or wavelet not in WAVELETS:
        raise ValueError(f"unknown wavelet {wavelet!r}; choose one of {sorted(WAVELETS)}")
    return WAVELETS[wavelet]


def _shift(y: jax.Array, k: int) -> jax.Array:
    """`out[n] = y[n + k]` along axis -2, zero outside the array."""
    if k == 0:
        return y
    n = y.shape[-2]
    if abs(k) >= n:
        return jnp.zeros_like(y)
    zeros = jnp.zeros(y.shape[:-2] + (abs(k),) + y.shape[-1:], y.dtype)
    if k > 0:
        return jnp.concatenate([y[..., k:, :], zeros], axis=-2)
    return jnp.concatenate([zeros, y[..., :k, :]], axis=-2)


def _lift(e: jax.Array, o: jax.Array, scheme: LiftingScheme, inverse: bool):
    """Lifting steps on whole streams, zero outside them (the causal mode's boundary)."""
    steps = reversed(scheme.steps) if inverse else scheme.steps
    sign = -1.0 if inverse else 1.0
    for target, taps in steps:
        src = e if target == "o" else o
        delta = sum(c * _shift(src, k) for k, c in taps)
        if target == "o":
            o = o + sign * delta
        else:
            e = e + sign * delta
    return e, o


def _details_tuple(owner: str, details: Any) -> tuple:
    if not isinstance(details, (tuple, list)):
        raise TypeError(
            f"{owner}.details must be a tuple of arrays (one per level, finest first), "
            f"got {type(details).__name__}"
        )
    if not details:
        raise ValueError(
            f"{owner}.details is empty: a transform has at least one level, so one detail "
            "array per level (finest first)"
        )
    return tuple(details)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=("approx", "details"),
    meta_fields=("wavelet", "mode", "length"),
)
@dataclasses.dataclass(frozen=True)
class Coeffs:
    """Decimated coefficients and the transform that made them.

    Arrays (pytree leaves): `approx` (..., T_L, C) and `details[l]` (..., T_l, C) of level
    l+1, finest first. Static metadata (part of the tree structure, so it passes through
    `jit`, `vmap`, `grad` and `jax.tree.map` unchanged): `wavelet`, `mode` and the signal's
    time `length`; `levels` is ``len(details)``. `synthesize(coeffs)` reads all of them.
    Change arrays with `replace` (e.g. ``c.replace(approx=0 * c.approx)``).
    """

    approx: jax.Array
    details: tuple[jax.Array, ...]
    wavelet: str
    mode: Mode
    length: int

    def __post_init__(self) -> None:
        # Runs again whenever JAX rebuilds the tree (leaves may then be tracers or
        # placeholders), so only the static fields and the tree's shape are checked here.
        details = _details_tuple("Coeffs", self.details)
        object.__setattr__(self, "details", details)
        _scheme(self.wavelet)
        if self.mode not in MODES:
            raise ValueError(f"Coeffs.mode: unknown mode {self.mode!r}; choose one of {MODES}")
        levels = len(details)
        length = _int_arg("Coeffs.length", self.length, 2**levels)
        if self.mode == "periodization" and length % 2**levels:
            raise ValueError(
                f"Coeffs.length={length} is not divisible by 2**levels = {2**levels}, as "
                "mode='periodization' needs"
            )
        object.__setattr__(self, "length", length)

    @property
    def levels(self) -> int:
        """Number of levels: one detail array each."""
        return len(self.details)

    def replace(self, **changes: Any) -> Coeffs:
        """A copy with some fields replaced (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)


def _level_lengths(length: int, levels: int, mode: str, scheme: LiftingScheme) -> tuple[int, ...]:
    """Input length of each level (static)."""
    out = []
    front = 2 * scheme.lookahead + scheme.phase
    for _ in range(levels):
        out.append(length)
        if mode == "periodization":
            length //= 2
        else:
            length = (length + front + (length + front) % 2) // 2
    return tuple(out)


def valid_lengths(levels: int, mode: Mode = "periodization", limit: int = 64) -> list[int]:
    """Lengths up to `limit` that `analyze(..., levels=levels, mode=mode)` accepts."""
    levels, limit = _int_arg("levels", levels), _int_arg("limit", limit)
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {MODES}")
    if mode == "periodization":
        return [n for n in range(1, limit + 1) if n % (2**levels) == 0]
    return list(range(2**levels, limit + 1))


def _check_classical(x: jax.Array, wavelet: str, levels: int, mode: str) -> LiftingScheme:
    scheme = _scheme(wavelet)
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {MODES}")
    check_rank("x", x, 2, _LAYOUT)
    check_floating("x", x)
    n = x.shape[-2]
    if n < 2**levels:
        raise ValueError(
            f"x has {n} time steps, too short for {levels} levels: need at least {2**levels}"
        )
    if mode == "periodization" and n % (2**levels):
        raise ValueError(
            f"mode='periodization' with levels={levels} needs a time length divisible by "
            f"{2**levels} (e.g. {valid_lengths(levels, mode, 8 * 2**levels)[:6]}), got {n}; "
            "use mode='causal' for any length"
        )
    check_finite("x", x)
    return scheme


def _wrap(y: jax.Array, start: int, stop: int) -> jax.Array:
    """``y[start:stop]`` along axis -2 with indices taken modulo its length (circular)."""
    n = y.shape[-2]
    pieces, i = [], start
    while i < stop:
        k = i % n
        take = min(n - k, stop - i)
        pieces.append(y[..., k : k + take, :])
        i += take
    return pieces[0] if len(pieces) == 1 else jnp.concatenate(pieces, axis=-2)


def _reach(scheme: LiftingScheme) -> int:
    """Samples of circular margin (per stream and side) that all lifting steps together read."""
    return sum(max(abs(k) for k, _ in taps) for _, taps in scheme.steps)


def _lift_windows(
    e: jax.Array,
    o: jax.Array,
    lo: int,
    scheme: LiftingScheme,
    inverse: bool,
) -> tuple[jax.Array, int, jax.Array, int]:
    """Lifting steps on windows of the streams, by slicing alone (no shifts, no padding).

    ``e[i]`` and ``o[i]`` hold stream index ``lo + i``. Each step keeps the part of its target
    whose taps all fall inside the source window, so the windows shrink by the taps' reach and
    every step is a fusible slice-multiply-add. Returns ``(e, lo_e, o, lo_o)``.
    """
    steps = reversed(scheme.steps) if inverse else scheme.steps
    sign = -1.0 if inverse else 1.0
    win = {"e": [e, lo], "o": [o, lo]}
    for target, taps in steps:
        (t, lo_t), (src, lo_s) = win[target], win["e" if target == "o" else "o"]
        ks = [k for k, _ in taps]
        new_lo = max(lo_t, lo_s - min(ks))
        new_hi = min(lo_t + t.shape[-2], lo_s + src.shape[-2] - max(ks))
        delta = sum(
            c * src[..., new_lo + k - lo_s : new_hi + k - lo_s, :] for k, c in taps
        )
        win[target] = [t[..., new_lo - lo_t : new_hi - lo_t, :] + sign * delta, new_lo]
    return win["e"][0], win["e"][1], win["o"][0], win["o"][1]


def _window(y: jax.Array, lo: int, start: int, stop: int) -> jax.Array:
    """Stream indices ``[start, stop)`` of a window that starts at stream index ``lo``."""
    if start < lo or stop > lo + y.shape[-2]:
        raise AssertionError(f"window [{lo}, {lo + y.shape[-2]}) misses [{start}, {stop})")
    return y[..., start - lo : stop - lo, :]


def _analyze_periodic_level(s: jax.Array, scheme: LiftingScheme) -> tuple[jax.Array, jax.Array]:
    """One circular level: ``e[n] = s[2n - phase]``, ``o[n] = s[2n + 1 - phase]`` (mod length).

    The input is extended circularly once (by the steps' reach), then lifted by slicing, so
    XLA fuses a level into one pass instead of a circular shift per tap.
    """
    m, r, p = s.shape[-2] // 2, _reach(scheme), scheme.phase
    ext = _wrap(s, -2 * r - p, 2 * (m + r) - p)
    e, lo_e, o, lo_o = _lift_windows(ext[..., 0::2, :], ext[..., 1::2, :], -r, scheme, False)
    return _window(e, lo_e, 0, m), _window(o, lo_o, 0, m)


def _synthesize_periodic_level(e: jax.Array, o: jax.Array, scheme: LiftingScheme) -> jax.Array:
    """Inverse of `_analyze_periodic_level`: streams (..., m, C) -> signal (..., 2m, C)."""
    m, p = e.shape[-2], scheme.phase
    r = _reach(scheme) + p
    e, lo_e, o, lo_o = _lift_windows(_wrap(e, -r, m + r), _wrap(o, -r, m + r), -r, scheme, True)
    # s[i] = s'[i + phase] with s'[2n] = e[n], s'[2n + 1] = o[n]
    first, second = (
        (_window(e, lo_e, 0, m), _window(o, lo_o, 0, m))
        if p == 0
        else (_window(o, lo_o, 0, m), _window(e, lo_e, 1, m + 1))
    )
    s = jnp.stack([first, second], axis=-2)
    return s.reshape(s.shape[:-3] + (2 * m, s.shape[-1]))


@functools.partial(jax.jit, static_argnames=("wavelet", "levels", "mode"))
def _analyze_classical(
    x: jax.Array, wavelet: str, levels: int, mode: str
) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    scheme = WAVELETS[wavelet]
    details = []
    s = x
    for _ in range(levels):
        if mode == "periodization":
            e, o = _analyze_periodic_level(s, scheme)
        else:
            n = s.shape[-2]
            front = 2 * scheme.lookahead + scheme.phase
            pad = [(0, 0)] * (s.ndim - 2) + [(front, (n + front) % 2), (0, 0)]
            s = jnp.pad(s, pad)
            e, o = _lift(s[..., 0::2, :], s[..., 1::2, :], scheme, inverse=False)
        details.append(o * scheme.scale_o)
        s = e * scheme.scale_e
    return s, tuple(details)


@functools.partial(jax.jit, static_argnames=("wavelet", "mode", "lengths"))
def _synthesize_classical(
    approx: jax.Array,
    details: tuple[jax.Array, ...],
    wavelet: str,
    mode: str,
    lengths: tuple[int, ...],
) -> jax.Array:
    scheme = WAVELETS[wavelet]
    s = approx
    for level in reversed(range(len(details))):
        e = s / scheme.scale_e
        o = details[level] / scheme.scale_o
        if mode == "periodization":
            s = _synthesize_periodic_level(e, o, scheme)
            continue
        e, o = _lift(e, o, scheme, inverse=True)
        s = jnp.stack([e, o], axis=-2).reshape(e.shape[:-2] + (2 * e.shape[-2], e.shape[-1]))
        front = 2 * scheme.lookahead + scheme.phase
        s = s[..., front : front + lengths[level], :]
    return s


def _use_pallas(
    kernel: str, scheme: LiftingScheme, shape, levels: int, dtype, mode: str
) -> bool:
    """Resolve `kernel` for a classical transform: True runs `lifting_kernels`."""
    if kernel not in KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; choose one of {KERNELS}")
    if kernel == "xla":
        return False
    why = lifting_kernels.unsupported_reason(
        _kernel_spec(scheme), scheme.orthogonal, mode, tuple(shape), levels, dtype
    )
    if kernel == "pallas" and why is not None:
        raise ValueError(f"kernel='pallas' cannot run {scheme.name!r} here: {why}; use 'xla'")
    if kernel == "auto" and not lifting_kernels.is_pointwise(scheme.steps, scheme.phase):
        if math.prod(shape) < lifting_kernels.HALO_AUTO_MIN_SIZE:  # not worth the compile
            return False
    return why is None and (kernel == "pallas" or jax.default_backend() == "gpu")


def _kernel_spec(scheme: LiftingScheme) -> lifting_kernels.Spec:
    return scheme.steps, scheme.phase, scheme.scale_e, scheme.scale_o


def pywt_convention(wavelet: str) -> tuple[float, int]:
    """`(detail_sign, detail_shift)` relating our periodization coefficients to pywt's.

    At every level, ``pywt_cA == approx`` exactly and
    ``pywt_cD == detail_sign * roll(detail, detail_shift, axis=-2)``. Haar: ``(-1, 0)`` (our
    detail is odd - even). db2: ``(-1, -1)``: the lifting detail of block n+1 is pywt's
    coefficient n (the factorisation's detail lags its approximation by one block).
    """
    conventions = {"haar": (-1.0, 0), "db2": (-1.0, -1)}
    if wavelet not in conventions:
        raise ValueError(f"pywt convention is documented for 'haar' and 'db2', not {wavelet!r}")
    return conventions[wavelet]


# --------------------------------------------------------------------------------------------
# Redundant (undecimated) lifting: learnable and fixed
# --------------------------------------------------------------------------------------------


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=("predict", "update"),
    meta_fields=("dilations", "causal"),
)
@dataclasses.dataclass(frozen=True)
class RedundantParams:
    """Learnable redundant lifting: per level a stack of P kernels and of U kernels.

    `predict[l][i]` and `update[l][i]` have shape (kernel_size, C, C); `dilations[l]` is the
    dilation of level l's convolutions; `causal=False` gives the non-causal ablation.
    """

    predict: tuple[tuple[jax.Array, ...], ...]
    update: tuple[tuple[jax.Array, ...], ...]
    dilations: tuple[int, ...]
    causal: bool = True

    def __post_init__(self) -> None:  # static fields and tree shape only (see `Coeffs`)
        levels = len(self.dilations)
        if levels < 1 or len(self.predict) != levels or len(self.update) != levels:
            raise ValueError(
                f"RedundantParams needs one predict and one update stack per level: got "
                f"{len(self.predict)} predict, {len(self.update)} update stacks and "
                f"{levels} dilations"
            )
        if any(len(stack) < 1 for stack in (*self.predict, *self.update)):
            raise ValueError("RedundantParams: every predict/update stack needs >= 1 kernel")


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=(), meta_fields=("wavelet", "dilations")
)
@dataclasses.dataclass(frozen=True)
class FixedRedundantParams:
    """Non-learnable redundant lifting ("haar" or "db2") with a dilation per level."""

    wavelet: str
    dilations: tuple[int, ...]

    def __post_init__(self) -> None:
        fixed_level(self.wavelet)
        dilations = dilation_schedule(max(len(self.dilations), 1), self.dilations)
        object.__setattr__(self, "dilations", dilations)


LIFTINGS = ("learned", "haar", "db2")


def _lifting_of(params: RedundantParams | FixedRedundantParams) -> tuple[str, bool]:
    """(lifting kind, causal) of redundant params: "learned" or the fixed wavelet's name."""
    if isinstance(params, FixedRedundantParams):
        return params.wavelet, True
    return "learned", bool(params.causal)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=("smooth", "details"),
    meta_fields=("lifting", "dilations", "causal"),
)
@dataclasses.dataclass(frozen=True)
class RedundantCoeffs:
    """Redundant coefficients and the structure of the lifting that made them.

    Arrays (pytree leaves), all (..., T, C): the `smooth` stream and `details[l]` of level
    l+1, finest first. Static metadata: `lifting` ("learned", or the fixed wavelet "haar" /
    "db2"), the per-level `dilations` and `causal`. Fixed liftings are all static, so
    `synthesize(coeffs)` rebuilds them; a learned one needs its params, which must have this
    structure (the weights themselves are arrays and cannot be recorded). Change arrays with
    `replace`.
    """

    smooth: jax.Array
    details: tuple[jax.Array, ...]
    lifting: str
    dilations: tuple[int, ...]
    causal: bool = True

    def __post_init__(self) -> None:  # static fields and tree shape only (see `Coeffs`)
        details = _details_tuple("RedundantCoeffs", self.details)
        object.__setattr__(self, "details", details)
        if self.lifting not in LIFTINGS:
            raise ValueError(
                f"RedundantCoeffs.lifting: unknown lifting {self.lifting!r}; choose one of "
                f"{LIFTINGS}"
            )
        dilations = dilation_schedule(len(details), self.dilations)
        object.__setattr__(self, "dilations", dilations)
        if not isinstance(self.causal, (bool, np.bool_)):
            raise TypeError(f"RedundantCoeffs.causal must be a bool, got {self.causal!r}")
        if self.lifting != "learned" and not self.causal:
            raise ValueError(f"RedundantCoeffs: the fixed {self.lifting!r} lifting is causal")

    @property
    def levels(self) -> int:
        """Number of levels: one detail stream each."""
        return len(self.details)

    def replace(self, **changes: Any) -> RedundantCoeffs:
        """A copy with some fields replaced (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)


def dilation_schedule(
    levels: int, dilations: Literal["constant", "exponential"] | Sequence[int] = "constant"
) -> tuple[int, ...]:
    """Per-level dilations: "constant" = 2 everywhere (official code), "exponential" = 2**l."""
    levels = _int_arg("levels", levels)
    if isinstance(dilations, str):
        if dilations == "constant":
            return (2,) * levels
        if dilations == "exponential":
            return tuple(2**level for level in range(levels))
        raise ValueError(
            f"dilations must be 'constant', 'exponential' or {levels} positive ints, "
            f"got {dilations!r}"
        )
    try:
        out = tuple(_int_arg("dilations", d) for d in dilations)
    except (TypeError, ValueError):
        out = ()
    if len(out) != levels:
        raise ValueError(f"dilations must be {levels} positive ints, got {dilations!r}")
    return out


def init(
    key: jax.Array,
    channels: int,
    levels: int,
    kernel_size: int = 3,
    *,
    dilations: Literal["constant", "exponential"] | Sequence[int] = "constant",
    depth: int = 1,
    causal: bool = True,
    dtype: jnp.dtype = jnp.float32,
) -> RedundantParams:
    """Random learnable lifting params: `levels` levels of `depth`-layer P and U conv stacks.

    Every kernel is (kernel_size, channels, channels), normal with std
    ``1 / sqrt(kernel_size * channels)``.
    """
    channels, levels = _int_arg("channels", channels), _int_arg("levels", levels)
    kernel_size, depth = _int_arg("kernel_size", kernel_size), _int_arg("depth", depth)
    if not isinstance(causal, (bool, np.bool_)):
        raise TypeError(f"causal must be a bool, got {causal!r}")
    dil = dilation_schedule(levels, dilations)
    scale = 1.0 / math.sqrt(kernel_size * channels)
    keys = jax.random.split(key, (levels, 2, depth))

    def stack(ks):
        return tuple(
            scale * jax.random.normal(k, (kernel_size, channels, channels), dtype) for k in ks
        )

    return RedundantParams(
        predict=tuple(stack(keys[level, 0]) for level in range(levels)),
        update=tuple(stack(keys[level, 1]) for level in range(levels)),
        dilations=dil,
        causal=bool(causal),
    )


def fixed(
    wavelet: Literal["haar", "db2"],
    levels: int,
    *,
    dilations: Literal["constant", "exponential"] | Sequence[int] = "constant",
) -> FixedRedundantParams:
    """Fixed (non-learnable) redundant lifting params with the learnable interface."""
    fixed_level(wavelet)
    return FixedRedundantParams(wavelet, dilation_schedule(levels, dilations))


def _conv_stack(x: jax.Array, kernels: tuple[jax.Array, ...], dilation: int, causal: bool):
    for kernel in kernels:
        x = causal_conv1d(x, kernel, dilation=dilation, causal=causal)
    return x


@dataclasses.dataclass(frozen=True)
class FixedLevel:
    """One fixed redundant lifting level: steps ``(target, ((lag_in_dilations, coeff), ...))``.

    Target "d" does ``d_t += sum c * e_{t - lag*dilation}``; target "s" does
    ``s_t += sum c * d_{t - lag*dilation}``; lags are >= 0, so every step is causal and exactly
    invertible on finite sequences. Finally ``s *= scale_s`` and ``d *= scale_d``.
    """

    wavelet: str
    steps: tuple[tuple[str, tuple[tuple[int, float], ...]], ...]
    scale_s: float
    scale_d: float


_FIXED_LEVELS = {
    # d_t = odd_t - even_{t-δ};  s_t = even_t - d_t / 2  (= (x_t + x_{t-δ}) / 2 when even = odd).
    "haar": FixedLevel("haar", (("d", ((1, -1.0),)), ("s", ((0, -0.5),))), 1.0, 1.0),
    # db2's Daubechies–Sweldens lifting coefficients à trous (blocks of two dilations); its
    # one anticausal tap (d1[n+1]) is taken at lag 0 so the level stays causal and exact.
    "db2": FixedLevel(
        "db2",
        (
            ("s", ((0, _S3),)),
            ("d", ((0, -_S3 / 4.0), (2, -(_S3 - 2.0) / 4.0))),
            ("s", ((0, -1.0),)),
        ),
        (_S3 - 1.0) / _R2,
        (_S3 + 1.0) / _R2,
    ),
}


def fixed_level(wavelet: Literal["haar", "db2"]) -> FixedLevel:
    """The fixed redundant lifting level for `wavelet` ("haar" or "db2")."""
    if wavelet not in _FIXED_LEVELS:
        raise ValueError(
            f"unknown fixed redundant wavelet {wavelet!r}; choose one of {sorted(_FIXED_LEVELS)}"
        )
    return _FIXED_LEVELS[wavelet]


def _lagged(y: jax.Array, taps: tuple[tuple[int, float], ...], dilation: int) -> jax.Array:
    return sum(c * _shift(y, -lag * dilation) for lag, c in taps)


def fixed_level_analyze(
    level: FixedLevel, even: jax.Array, odd: jax.Array, *, dilation: int
) -> tuple[jax.Array, jax.Array]:
    """One fixed causal lifting level: `(even, odd)` (..., T, C) each -> `(s, d)` (..., T, C)."""
    if even.shape != odd.shape:
        raise ValueError(f"even and odd must have equal shapes, got {even.shape} vs {odd.shape}")
    s, d = even, odd
    for target, taps in level.steps:
        if target == "d":
            d = d + _lagged(s, taps, dilation)
        else:
            s = s + _lagged(d, taps, dilation)
    return s * level.scale_s, d * level.scale_d


def fixed_level_synthesize(
    level: FixedLevel, s: jax.Array, d: jax.Array, *, dilation: int
) -> tuple[jax.Array, jax.Array]:
    """Exact inverse of `fixed_level_analyze`: `(s, d)` -> `(even, odd)`, all (..., T, C)."""
    s, d = s / level.scale_s, d / level.scale_d
    for target, taps in reversed(level.steps):
        if target == "d":
            d = d - _lagged(s, taps, dilation)
        else:
            s = s - _lagged(d, taps, dilation)
    return s, d


@jax.jit
def _analyze_redundant(
    x: jax.Array, params: RedundantParams | FixedRedundantParams
) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    s, details = x, []
    for level, dilation in enumerate(params.dilations):
        even, odd = s, s
        if isinstance(params, FixedRedundantParams):
            s, d = fixed_level_analyze(
                fixed_level(params.wavelet), even, odd, dilation=dilation
            )
        else:
            d = odd - _conv_stack(even, params.predict[level], dilation, params.causal)
            s = even + _conv_stack(d, params.update[level], dilation, params.causal)
        details.append(d)
    return s, tuple(details)


@jax.jit
def _synthesize_redundant(
    smooth: jax.Array,
    details: tuple[jax.Array, ...],
    params: RedundantParams | FixedRedundantParams,
) -> jax.Array:
    s = smooth
    for level in reversed(range(len(params.dilations))):
        dilation, d = params.dilations[level], details[level]
        if isinstance(params, FixedRedundantParams):
            even, odd = fixed_level_synthesize(
                fixed_level(params.wavelet), s, d, dilation=dilation
            )
        else:
            even = s - _conv_stack(d, params.update[level], dilation, params.causal)
            odd = d + _conv_stack(even, params.predict[level], dilation, params.causal)
        s = 0.5 * (even + odd)  # plain merge of the two (identical) reconstructed copies
    return s


def _check_params(params: RedundantParams | FixedRedundantParams) -> int | None:
    """Channels of learned params, after checking that every kernel is (K, C, C) with one C
    (None for fixed params, which take any channels)."""
    if isinstance(params, FixedRedundantParams):
        return None
    channels = None
    for name, stacks in (("predict", params.predict), ("update", params.update)):
        for level, stack in enumerate(stacks):
            for i, kernel in enumerate(stack):
                shape = tuple(getattr(kernel, "shape", ()))
                ok = len(shape) == 3 and shape[1] == shape[2]
                if ok and channels is not None and shape[1] != channels:
                    ok = False
                if not ok:
                    same = "" if channels is None else f" with C={channels} as every kernel before"
                    raise ValueError(
                        f"params.{name}[{level}][{i}] must have shape (kernel_size, C, C){same}, "
                        f"got {shape}; params stacked over seeds go through jax.vmap around "
                        "analyze/synthesize"
                    )
                channels = shape[1]
    return channels


def _check_redundant(x: jax.Array, channels: int | None) -> None:
    check_rank("x", x, 2, _LAYOUT)
    check_floating("x", x)
    if channels is not None and x.shape[-1] != channels:
        raise ValueError(
            f"x must have shape {_LAYOUT} with channels={channels} (from params), "
            f"got {tuple(x.shape)}"
        )
    check_finite("x", x)


def _check_kernel_redundant(kernel: str) -> None:
    if kernel not in KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; choose one of {KERNELS}")
    if kernel == "pallas":
        raise ValueError(
            "kernel='pallas' runs classical wavelets only; the redundant lifting runs on XLA "
            "(use 'auto' or 'xla')"
        )


def _check_same_dtype(name: str, array: jax.Array, ref_name: str, ref: jax.Array) -> None:
    if array.dtype != ref.dtype:
        raise TypeError(
            f"{name} has dtype {array.dtype} but {ref_name} has {ref.dtype}: cast the "
            "coefficients to one dtype"
        )


def _check_classical_coeffs(coeffs: Coeffs, scheme: LiftingScheme) -> tuple[int, ...]:
    """Check every coefficient array against `coeffs.approx` (batch and channels) and the
    recorded length (time); returns each level's input length."""
    approx, levels, length = coeffs.approx, coeffs.levels, coeffs.length
    check_rank("coeffs.approx", approx, 2, _LAYOUT)
    check_floating("coeffs.approx", approx)
    lead, channels = tuple(approx.shape[:-2]), approx.shape[-1]
    expected = _level_lengths(length, levels + 1, coeffs.mode, scheme)[1:]
    source = (
        f"a length-{length} signal with {levels} levels of {coeffs.wavelet!r} "
        f"mode={coeffs.mode!r}"
    )
    if approx.shape[-2] != expected[-1]:
        raise ValueError(
            f"coeffs.approx has {approx.shape[-2]} time steps, but {source} gives "
            f"{expected[-1]}"
        )
    for level, d in enumerate(coeffs.details):
        name = f"coeffs.details[{level}]"
        check_rank(name, d, 2, _LAYOUT)
        want = lead + (expected[level], channels)
        if tuple(d.shape) != want:
            raise ValueError(
                f"{name} (level {level + 1}) must have shape {want}: the batch {lead} and "
                f"{channels} channels of coeffs.approx, and the {expected[level]} time steps "
                f"of {source}; got {tuple(d.shape)}"
            )
        _check_same_dtype(name, d, "coeffs.approx", approx)
    return _level_lengths(length, levels, coeffs.mode, scheme)


def _check_redundant_coeffs(coeffs: RedundantCoeffs, channels: int | None) -> None:
    smooth = coeffs.smooth
    check_rank("coeffs.smooth", smooth, 2, _LAYOUT)
    check_floating("coeffs.smooth", smooth)
    if channels is not None and smooth.shape[-1] != channels:
        raise ValueError(
            f"coeffs.smooth must have shape {_LAYOUT} with channels={channels} (from params), "
            f"got {tuple(smooth.shape)}"
        )
    for level, d in enumerate(coeffs.details):
        name = f"coeffs.details[{level}]"
        check_rank(name, d, 2, _LAYOUT)
        if d.shape != smooth.shape:
            raise ValueError(
                f"{name} (level {level + 1}) must have the shape of coeffs.smooth "
                f"{tuple(smooth.shape)} (every redundant stream is (..., T, C)), "
                f"got {tuple(d.shape)}"
            )
        _check_same_dtype(name, d, "coeffs.smooth", smooth)


def _agree(name: str, given: Any, recorded: Any) -> None:
    if given is not None and given != recorded:
        raise ValueError(
            f"{name}={given!r} conflicts with coeffs.{name}={recorded!r}, which analyze "
            f"recorded; drop the argument (synthesize reads it from the coefficients) or pass "
            f"{recorded!r}"
        )


def _describe(lifting: str, dilations: tuple[int, ...], causal: bool) -> str:
    return f"lifting={lifting!r}, dilations={dilations}, causal={causal}"


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------

Params = RedundantParams | FixedRedundantParams


def analyze(
    x: jax.Array,
    wavelet: str | Params = "db2",
    *,
    levels: int | None = None,
    mode: Mode | None = None,
    kernel: Kernel = "auto",
) -> Coeffs | RedundantCoeffs:
    """Wavelet analysis along time of `x` (..., T, C).

    With a wavelet name: decimated `Coeffs(approx (..., T/2**L, C), details, wavelet, mode,
    length=T)` (finest detail first); `levels` defaults to 1 and `mode` to
    ``"periodization"``. With `RedundantParams` (from `init`) or `FixedRedundantParams` (from
    `fixed`): `RedundantCoeffs(smooth, details, ...)`, every stream (..., T, C); the params fix
    the levels (a `levels` that differs raises) and there is no `mode`. `kernel` picks the
    classical path: ``"auto"`` (one-pass Pallas kernels where they apply on a GPU, else XLA),
    ``"xla"`` or ``"pallas"`` (see the module doc).
    """
    if isinstance(wavelet, (RedundantParams, FixedRedundantParams)):
        params = wavelet
        if levels is not None and _int_arg("levels", levels) != len(params.dilations):
            raise ValueError(
                f"levels={levels!r} conflicts with the params' {len(params.dilations)} levels; "
                "drop `levels` (redundant params fix it)"
            )
        if mode is not None:
            raise ValueError(
                f"mode={mode!r} applies to classical wavelets only; the redundant lifting has "
                "one boundary (zero history before t=0): drop `mode`"
            )
        _check_kernel_redundant(kernel)
        _check_redundant(x, _check_params(params))
        smooth, details = _analyze_redundant(x, params)
        kind, causal = _lifting_of(params)
        return RedundantCoeffs(smooth, details, kind, params.dilations, causal)
    levels = 1 if levels is None else _int_arg("levels", levels)
    mode = "periodization" if mode is None else mode
    scheme = _check_classical(x, wavelet, levels, mode)
    if _use_pallas(kernel, scheme, x.shape, levels, x.dtype, mode):
        interpret = jax.default_backend() == "cpu"
        approx, details = lifting_kernels.analyze(x, _kernel_spec(scheme), levels, interpret)
    else:
        approx, details = _analyze_classical(x, wavelet, levels, mode)
    return Coeffs(approx, tuple(details), wavelet, mode, x.shape[-2])


def synthesize(
    coeffs: Coeffs | RedundantCoeffs,
    wavelet: str | Params | None = None,
    *,
    mode: Mode | None = None,
    length: int | None = None,
    kernel: Kernel = "auto",
) -> jax.Array:
    """Inverse of `analyze`: coefficients -> signal (..., T, C).

    Classical `Coeffs` record their wavelet, mode and length, so ``synthesize(coeffs)`` needs
    nothing else; a `wavelet`, `mode` or `length` passed anyway must equal the record (else
    ValueError naming both). Redundant: pass the params for a learned lifting (their
    structure must match the record: lifting kind, dilations, causal); a fixed one is rebuilt
    from the record. Every coefficient array is checked against the others (batch, channels,
    time steps, dtype) and against the params (channels). `kernel` as in `analyze` (either
    path inverts either path's coefficients).
    """
    if isinstance(coeffs, RedundantCoeffs):
        return _synthesize_redundant_checked(coeffs, wavelet, mode, length, kernel)
    if not isinstance(coeffs, Coeffs):
        raise TypeError(
            "coeffs must be Coeffs (from analyze with a wavelet name) or RedundantCoeffs "
            f"(from analyze with params), got {type(coeffs).__name__}"
        )
    if isinstance(wavelet, (RedundantParams, FixedRedundantParams)):
        raise TypeError(
            f"coeffs are classical Coeffs of {coeffs.wavelet!r}, which redundant params cannot "
            "synthesize: drop the params (synthesize reads the wavelet from the coefficients)"
        )
    if wavelet is not None:
        _scheme(wavelet)
    if mode is not None and mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {MODES}")
    _agree("wavelet", wavelet, coeffs.wavelet)
    _agree("mode", mode, coeffs.mode)
    _agree("length", None if length is None else _int_arg("length", length), coeffs.length)
    scheme = _scheme(coeffs.wavelet)
    lengths = _check_classical_coeffs(coeffs, scheme)
    approx = coeffs.approx
    shape = approx.shape[:-2] + (coeffs.length, approx.shape[-1])
    if _use_pallas(kernel, scheme, shape, coeffs.levels, approx.dtype, coeffs.mode):
        interpret = jax.default_backend() == "cpu"
        return lifting_kernels.synthesize(
            approx, coeffs.details, _kernel_spec(scheme), interpret
        )
    return _synthesize_classical(approx, coeffs.details, coeffs.wavelet, coeffs.mode, lengths)


def _synthesize_redundant_checked(
    coeffs: RedundantCoeffs, params: Any, mode: Any, length: Any, kernel: str
) -> jax.Array:
    if mode is not None or length is not None:
        raise ValueError(
            "mode and length apply to classical Coeffs; RedundantCoeffs keep every stream at "
            "the signal's length: drop them"
        )
    _check_kernel_redundant(kernel)
    if params is None:
        if coeffs.lifting == "learned":
            raise ValueError(
                "coeffs come from a learned redundant lifting: pass its params, "
                "synthesize(coeffs, params)"
            )
        params = fixed(coeffs.lifting, coeffs.levels, dilations=coeffs.dilations)
    if not isinstance(params, (RedundantParams, FixedRedundantParams)):
        raise TypeError(
            "RedundantCoeffs are synthesized with the params that analyzed them "
            f"(RedundantParams or FixedRedundantParams), got {params!r}"
        )
    kind, causal = _lifting_of(params)
    ours = (kind, params.dilations, causal)
    theirs = (coeffs.lifting, coeffs.dilations, coeffs.causal)
    if ours != theirs:
        raise ValueError(
            f"params ({_describe(*ours)}) are not the lifting that made coeffs "
            f"({_describe(*theirs)}): pass the params given to analyze"
        )
    _check_redundant_coeffs(coeffs, _check_params(params))
    return _synthesize_redundant(coeffs.smooth, coeffs.details, params)


def _one_band_each(coeffs: Coeffs | RedundantCoeffs) -> list[Coeffs | RedundantCoeffs]:
    """Copies of `coeffs` that keep one band each (details finest first, then the
    approximation / smooth stream) and zero every other array."""
    zero = jax.tree.map(jnp.zeros_like, coeffs)
    top = "approx" if isinstance(coeffs, Coeffs) else "smooth"
    out = []
    for level in range(coeffs.levels):
        details = list(zero.details)
        details[level] = coeffs.details[level]
        out.append(zero.replace(details=tuple(details)))
    out.append(zero.replace(**{top: getattr(coeffs, top)}))
    return out


def mra(
    x: jax.Array,
    wavelet: str | Params = "db2",
    *,
    levels: int | None = None,
    mode: Mode | None = None,
    kernel: Kernel = "auto",
) -> jax.Array:
    """Multiresolution analysis: `x` (..., T, C) -> bands (levels + 1, ..., T, C).

    ``bands[l]`` (l < levels) is the synthesis of level l+1's detail alone (every other
    coefficient zero), finest first; ``bands[levels]`` that of the approximation (classical)
    or smooth stream (redundant) alone. Arguments as in `analyze`. Synthesis is linear in the
    coefficients (the redundant P/U are convolutions without bias), so ``bands.sum(0)``
    equals `x` to float rounding, for every transform. Classical periodization equals
    ``pywt.mra(x, w, level, axis=-2, transform="dwt", mode="periodization")`` reversed
    (coarsest first there) with w = "haar", "db2", "bior2.2" (our "cdf53") or "bior4.4"
    ("cdf97").
    """
    coeffs = analyze(x, wavelet, levels=levels, mode=mode, kernel=kernel)
    params = wavelet if isinstance(coeffs, RedundantCoeffs) else None
    return jnp.stack([synthesize(c, params, kernel=kernel) for c in _one_band_each(coeffs)])


__all__ = [
    "Coeffs",
    "FixedLevel",
    "FixedRedundantParams",
    "KERNELS",
    "LIFTINGS",
    "LiftingScheme",
    "MODES",
    "RedundantCoeffs",
    "RedundantParams",
    "WAVELETS",
    "analyze",
    "causal_conv1d",
    "dilation_schedule",
    "fixed",
    "fixed_level",
    "fixed_level_analyze",
    "fixed_level_synthesize",
    "init",
    "mra",
    "pywt_convention",
    "synthesize",
    "valid_lengths",
]
