"""Time `wpjax.lifting` analyze+synthesize against PyWavelets and jaxwt, and GPU bytes/s
against bandwidth.

    python -m experiments.bench.lifting                 # (256, 1024, 64), 4 levels, CPU + pywt
    python -m experiments.bench.lifting --no-pywt       # e.g. on a GPU

The baselines time the same round trip (wavedec + waverec, same wavelet, levels, data and time
axis) for Haar and db2, next to wpjax's periodization rows: PyWavelets (NumPy/C, on the host)
in its periodization mode, and jaxwt (JAX convolutions, jitted, on the same device as wpjax;
timed when it is installed, `pip install jaxwt`) in its zero-padding mode, as it has no
periodization. For Haar at a length divisible by 2^levels the two modes compute the same
coefficients; for db2 jaxwt's keep a few extra boundary coefficients per level.

Prints a Markdown table (and writes it with a JSON copy under --out when given). Bytes/s counts
the minimum traffic of a round trip in float32: read x, write the coefficients, read them,
write the reconstruction (4 x the array size); "copy" is a measured `y = -x` on the same
device, the practical bandwidth ceiling, and "peak" the card's datasheet bandwidth. `analyze`
and `synthesize` are also timed alone, as a notebook calls them (2 x the array size each).

By default each call is timed from the host (dispatch included). `--loop K` times K chained
round trips (and K chained copies) inside one jitted `lax.fori_loop` instead and divides by K,
so that only the kernels and the gaps between them count: on a GPU, the figure to set against
the bandwidth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from experiments.bench.harness import benchmark_main, device_label, time_calls
from wpjax import lifting

# Datasheet HBM bandwidth (bytes/s) by jax device_kind substring.
PEAK_BANDWIDTH = {"H200": 4.8e12, "H100 PCIe": 2.0e12, "H100": 3.35e12, "A100": 2.0e12}


def _median_seconds(fn, *args, repeats: int) -> float:
    """Median seconds of `fn(*args)` over `repeats` calls after one that compiles."""
    return time_calls(lambda: fn(*args), repeats)["median_s"]


def _chained(fn, loop: int):
    """`fn` applied `loop` times in one jitted `lax.fori_loop` (each pass reads the last one's
    output, so XLA can neither hoist nor merge the passes); `fn` itself when `loop` is 0."""
    if loop <= 0:
        return jax.jit(fn)
    return jax.jit(lambda x: jax.lax.fori_loop(0, loop, lambda _, y: fn(y), x))


def _pywt_seconds(x: np.ndarray, wavelet: str, levels: int, repeats: int) -> float:
    import pywt

    def roundtrip():
        coeffs = pywt.wavedec(x, wavelet, mode="periodization", level=levels, axis=-2)
        return pywt.waverec(coeffs, wavelet, mode="periodization", axis=-2)

    return time_calls(roundtrip, repeats)["median_s"]


def _jaxwt_roundtrip(wavelet: str, levels: int, length: int):
    """jitted jaxwt wavedec + waverec along axis -2 (zero padding), cropped to `length`; None
    when jaxwt is not installed."""
    try:
        import jaxwt
    except ImportError:
        return None

    @jax.jit
    def roundtrip(x):
        c = jaxwt.wavedec(x, wavelet, mode="zero", level=levels, axis=-2)
        return jaxwt.waverec(c, wavelet, axis=-2)[..., :length, :]

    return roundtrip


def _paths(wavelet: str, args: argparse.Namespace, x: jax.Array) -> list[tuple[str, str]]:
    """(mode, kernel) rows for `wavelet`: each of `--kernels`, resolved ("auto" becomes the
    path `lifting` picks here: "pallas" or "xla"), once each; "pallas" is left out where the
    kernels do not apply (e.g. db2 causal, cdf97)."""
    scheme = lifting.WAVELETS[wavelet]
    rows = []
    for mode in args.modes:
        for k in args.kernels:
            try:
                pallas = lifting._use_pallas(k, scheme, x.shape, args.levels, x.dtype, mode)
            except ValueError:  # kernel="pallas" where it cannot run
                continue
            if (mode, "pallas" if pallas else "xla") not in rows:
                rows.append((mode, "pallas" if pallas else "xla"))
    return rows


def peak_bandwidth(device: jax.Device) -> float | None:
    """Datasheet bandwidth of `device` in bytes/s, or None when unknown (e.g. CPU)."""
    kind = getattr(device, "device_kind", "")
    for name, bw in PEAK_BANDWIDTH.items():
        if name in kind:
            return bw
    return None


def run(args: argparse.Namespace) -> list[dict]:
    """Benchmark every (wavelet, mode) and return one row dict each."""
    device = jax.devices()[0]
    shape = (args.batch, args.time, args.channels)
    x_np = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    x = jax.device_put(jnp.asarray(x_np), device)
    nbytes = x_np.nbytes
    per_call = max(args.loop, 1)  # chained passes per timed call
    copy_s = _median_seconds(_chained(jnp.negative, args.loop), x, repeats=args.repeats)
    copy_s /= per_call
    copy_bw = 2 * nbytes / copy_s
    peak = peak_bandwidth(device)
    rows = []
    for wavelet in args.wavelets:
        has_baselines = wavelet in ("haar", "db2")
        # jaxwt's jitted round trip, built once per wavelet (None: skipped or not installed)
        jw = _jaxwt_roundtrip(wavelet, args.levels, args.time) if args.jaxwt else None
        paths = _paths(wavelet, args, x)
        for mode, kernel in paths:

            def analyze(x, wavelet=wavelet, mode=mode, kernel=kernel):
                return lifting.analyze(x, wavelet, levels=args.levels, mode=mode, kernel=kernel)

            def synthesize(c, wavelet=wavelet, mode=mode, kernel=kernel):
                return lifting.synthesize(c, wavelet, mode=mode, length=args.time, kernel=kernel)

            def roundtrip(x):
                return synthesize(analyze(x))

            err = float(jnp.max(jnp.abs(jax.jit(roundtrip)(x) - x)))
            sec = _median_seconds(_chained(roundtrip, args.loop), x, repeats=args.repeats)
            sec /= per_call
            coeffs = jax.jit(analyze)(x)
            ana_s = _median_seconds(jax.jit(analyze), x, repeats=args.repeats)
            syn_s = _median_seconds(jax.jit(synthesize), coeffs, repeats=args.repeats)
            del coeffs
            row = {
                "wavelet": wavelet,
                "mode": mode,
                "kernel": kernel,
                "wpjax_ms": 1e3 * sec,
                "GB_per_s": 4 * nbytes / sec / 1e9,
                "frac_copy": (4 * nbytes / sec) / copy_bw,
                "frac_peak": (4 * nbytes / sec) / peak if peak else None,
                "analyze_ms": 1e3 * ana_s,
                "analyze_GB_per_s": 2 * nbytes / ana_s / 1e9,
                "synthesize_ms": 1e3 * syn_s,
                "synthesize_GB_per_s": 2 * nbytes / syn_s / 1e9,
                "max_err": err,
                "pywt_ms": None,
                "speedup_vs_pywt": None,
                "jaxwt_ms": None,
                "speedup_vs_jaxwt": None,
                "jaxwt_max_err": None,
            }
            # baselines once per (wavelet, mode), next to the first (default) path's row
            baseline = has_baselines and mode == "periodization" and kernel == paths[0][1]
            if args.pywt and baseline:
                pw = _pywt_seconds(x_np, wavelet, args.levels, max(3, args.repeats // 4))
                row["pywt_ms"] = 1e3 * pw
                row["speedup_vs_pywt"] = pw / sec
            if jw is not None and baseline:
                row["jaxwt_max_err"] = float(jnp.max(jnp.abs(jw(x) - x)))
                jsec = _median_seconds(_chained(jw, args.loop), x, repeats=args.repeats)
                jsec /= per_call
                row["jaxwt_ms"] = 1e3 * jsec
                row["speedup_vs_jaxwt"] = jsec / sec
            rows.append(row)
    header = {
        "device": device_label(device),
        "shape": shape,
        "levels": args.levels,
        "timer": f"device loop of {args.loop}" if args.loop > 0 else "host, per call",
        "copy_GB_per_s": copy_bw / 1e9,
        "peak_GB_per_s": peak / 1e9 if peak else None,
    }
    return [header] + rows


def to_markdown(result: list[dict]) -> str:
    """Render `run`'s output as a Markdown table."""
    head, rows = result[0], result[1:]
    fmt = lambda v, f: "–" if v is None else format(v, f)  # noqa: E731
    lines = [
        f"Device {head['device']}, x {tuple(head['shape'])} float32, {head['levels']} levels; "
        f"round trips timed by {head.get('timer', 'host, per call')}; "
        f"measured copy bandwidth {head['copy_GB_per_s']:.1f} GB/s"
        + (f", datasheet {head['peak_GB_per_s']:.0f} GB/s" if head["peak_GB_per_s"] else ""),
        "",
        "| wavelet | mode | kernel | wpjax ms | GB/s | of copy | of peak | analyze ms (GB/s) |"
        " synthesize ms (GB/s) | pywt ms | speed-up vs pywt | jaxwt ms | speed-up vs jaxwt |"
        " max err |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        alone = "".join(
            f"{r[k + '_ms']:.2f} ({r[k + '_GB_per_s']:.0f}) | " if r.get(k + "_ms") else "– | "
            for k in ("analyze", "synthesize")
        )
        lines.append(
            f"| {r['wavelet']} | {r['mode']} | {r.get('kernel', 'xla')} | {r['wpjax_ms']:.2f} | "
            f"{r['GB_per_s']:.1f} | "
            f"{fmt(r['frac_copy'], '.0%')} | {fmt(r['frac_peak'], '.0%')} | {alone}"
            f"{fmt(r['pywt_ms'], '.1f')} | {fmt(r['speedup_vs_pywt'], '.1f')} | "
            f"{fmt(r.get('jaxwt_ms'), '.2f')} | {fmt(r.get('speedup_vs_jaxwt'), '.1f')} | "
            f"{r['max_err']:.1e} |"
        )
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.lifting", description=__doc__,
                           epilog=cli.EPILOG, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=cli.positive_int, default=256, help="batch size (default 256)")
    p.add_argument("--time", type=cli.positive_int, default=1024, help="time steps (default 1024)")
    p.add_argument("--channels", type=cli.positive_int, default=64, help="channels (default 64)")
    p.add_argument("--levels", type=cli.positive_int, default=4,
                   help="decomposition levels (default 4)")
    p.add_argument(
        "--wavelets", nargs="+", default=["haar", "db2", "cdf53", "cdf97"],
        choices=list(lifting.WAVELETS), help="wavelets to time (default: all four)",
    )
    p.add_argument(
        "--modes", nargs="+", default=["periodization", "causal"], choices=list(lifting.MODES),
        help="boundary modes to time (default: both)",
    )
    p.add_argument(
        "--kernels", nargs="+", default=["auto", "xla"], choices=list(lifting.KERNELS),
        help="lifting paths to time (default: auto and xla; auto is the one-pass Pallas\n"
        "kernels for Haar and db2 periodization on a GPU, else xla; each path is timed once)",
    )
    p.add_argument("--repeats", type=cli.positive_int, default=20,
                   help="timed repetitions (median is kept; default 20)")
    p.add_argument(
        "--loop", type=cli.nonneg_int, default=0,
        help="time K chained round trips (and copies) in one jitted lax.fori_loop per call and\n"
        "divide by K, so host dispatch drops out (default 0: one call per timing)",
    )
    p.add_argument(
        "--no-pywt", dest="pywt", action="store_false", help="skip the PyWavelets baseline"
    )
    p.add_argument(
        "--no-jaxwt", dest="jaxwt", action="store_false",
        help="skip the jaxwt baseline (it is timed only where jaxwt is installed)",
    )
    p.add_argument("--out", type=Path, default=None, help="folder for bench_lifting.{md,json}")
    return p


def main(argv: list[str] | None = None) -> None:
    """Run, print and (with --out) save the table."""
    benchmark_main("bench_lifting", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
