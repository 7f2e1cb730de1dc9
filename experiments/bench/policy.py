"""Diffusion-policy call time against batch size: the latency of one policy call.

    python -m experiments.bench.policy                                 # DP-T, DDIM-10
    python -m experiments.bench.policy --batch 1 16 --preset quick --repeats 3   # CPU check

One policy call is `vmap(policy.act)` over `--batch` observation histories (Push-T's 20-d
keypoint observations, 2 steps), jitted on JAX's default device: the whole sampler (DDIM or
DDPM steps of the network) and the returned chunk of 2-d target actions (8 at paper size). This is
the call a robot makes at batch 1, that the original env's benchmark makes at batch 16 (one
window per env process, `bench.original_env --samplers`), and that the MJX eval loop
makes over thousands of envs (`bench.eval`). The policy is `harness.dp_policy`'s (DP-T or
DP-Wavelet at the paper's Push-T size, freshly initialised: the time does not depend on the
weights).

Each attention form of `--attn-impl` (default: both, `einsum` then `reduce`;
`SamplingOptions.attn_impl`) is timed at every batch size with the other sampling
options as given. Inputs stay on the device and each timed call is waited for, so a row
is the policy's own time: the median (and min) of `--repeats` calls after one untimed call,
which compiles (its time is reported too). The last columns give windows/s and each form's
speed relative to the first form at the same batch.

`--xla-options` screens XLA compiler options on the same call, in one process: each set
(`default`, or `name=value[,name=value...]`, XLA DebugOptions fields such as
`xla_gpu_enable_cublaslt=true`) compiles its own program through `jax.jit(...,
compiler_options=...)`, the per-program form of XLA_FLAGS. A set XLA rejects (unknown name,
failed compile, non-finite actions) gives a row with its error, not a crash (unless every
set fails). With several sets and `--rounds R`, each set's `--repeats` calls run in R
interleaved rounds, so that a drift in the device's speed falls on all sets alike, and every
row reports the largest change of its actions from the first set's (same inputs and keys),
since some options change the numerics.

    python -m experiments.bench.policy --batch 8192 --attn-impl einsum --rounds 3 \
        --xla-options default xla_gpu_enable_cublaslt=true xla_gpu_triton_gemm_any=true
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from experiments import cli
from experiments.bench.harness import (
    benchmark_main,
    device_label,
    dp_label,
    dp_policy_of_flags,
    sampling_record,
    sampling_text,
    time_calls,
    timed,
)

OBS_DIM = 20  # Push-T's keypoint observation (envs.pusht.PushT.observation_size)


def parse_xla_options(text: str) -> dict[str, bool | int | float | str]:
    """argparse type: `default` -> {}; `a=true,b=3` -> {"a": True, "b": 3} (XLA options)."""
    if text == "default":
        return {}
    opts: dict[str, bool | int | float | str] = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise argparse.ArgumentTypeError(
                f"expected 'default' or name=value[,name=value...], got {text!r}")
        v: bool | int | float | str = value.strip()
        if v.lower() in ("true", "false"):
            v = v.lower() == "true"
        else:
            for cast in (int, float):
                try:
                    v = cast(v)
                    break
                except ValueError:
                    pass
        opts[name.strip()] = v
    return opts


def options_label(opts: dict[str, Any]) -> str:
    """The `--xla-options` text of a parsed set (`default` for none)."""
    if not opts:
        return "default"
    return ",".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}"
                    for k, v in opts.items())


def policy_call(policy: Any, params: Any, batch: int, key: jax.Array,
                compiler_options: dict[str, Any] | None = None) -> Callable[[], jax.Array]:
    """A no-argument function making one jitted policy call over `batch` windows (fixed random
    observations and keys), compiled with `compiler_options`."""

    def act(params: Any, obs: jax.Array, key: jax.Array) -> jax.Array:
        # (batch, n_obs_steps, 20) -> (batch, n_action_steps, 2)
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(lambda o, k: policy.act(params, o, key=k))(obs, keys)

    jitted = jax.jit(act, compiler_options=compiler_options or None)
    k_obs, k_act = jax.random.split(key)
    obs = jax.block_until_ready(
        jax.random.uniform(k_obs, (batch, policy.obs_horizon, OBS_DIM), maxval=512.0))
    return lambda: jitted(params, obs, k_act)


def _checker(policy: Any, batch: int) -> Callable[[jax.Array], None]:
    def check(out: jax.Array) -> None:
        if out.shape != (batch, policy.action_horizon, 2) or not bool(jnp.isfinite(out).all()):
            raise RuntimeError(f"policy call returned shape {out.shape} or non-finite actions")
    return check


def time_policy(policy: Any, params: Any, batch: int, repeats: int,
                key: jax.Array) -> dict[str, float]:
    """Time one jitted policy call over `batch` windows (`time_calls`' keys)."""
    return time_calls(policy_call(policy, params, batch, key), repeats, _checker(policy, batch))


def time_option_sets(policy: Any, params: Any, batch: int, option_sets: list[dict[str, Any]],
                     repeats: int, rounds: int, key: jax.Array) -> list[dict[str, Any]]:
    """One result per set of XLA compiler options: `first_s`, `median_s`, `min_s` over
    `repeats` x `rounds` calls (the rounds interleaved across sets) and `max_abs_diff`, the
    largest change of its actions from the first set's; or `error` where the set failed."""
    check = _checker(policy, batch)
    calls: list[Callable[[], jax.Array] | None] = []
    results: list[dict[str, Any]] = []
    reference = None
    for opts in option_sets:
        try:
            call = policy_call(policy, params, batch, key, opts)
            out, first = timed(call)
            check(out)
        except Exception as e:  # noqa: BLE001 - XLA's errors vary by option and backend
            msg = " ".join(str(e).split())
            results.append({"error": f"{type(e).__name__}: {msg[:300]}"})
            calls.append(None)
            continue
        reference = out if reference is None else reference
        diff = float(jnp.max(jnp.abs(out.astype(jnp.float32) - reference.astype(jnp.float32))))
        results.append({"first_s": first, "max_abs_diff": diff, "times": []})
        calls.append(call)
    if reference is None:  # no set compiled: not an option's fault, so not a table
        raise RuntimeError(f"every XLA option set failed; the first: {results[0]['error']}")
    for _ in range(rounds):
        for call, res in zip(calls, results):
            for _ in range(repeats if call is not None else 0):
                res["times"].append(timed(call)[1])
    for res in results:
        ts = res.pop("times", None)
        if ts:
            res.update(median_s=statistics.median(ts), min_s=min(ts))
    return results


def run(args: argparse.Namespace) -> dict:
    """Every (sampler, attention form, batch, XLA option set) case; returns {"device",
    "policy", "rows"}. Each row's `vs_first` is its speed against the first case (first form,
    first option set) at the same sampler and batch."""
    option_sets = args.xla_options
    rows: list[dict[str, Any]] = []
    params = None
    for sampler, steps in args.samplers:
        for impl in args.attn_impl:
            policy, params, options = dp_policy_of_flags(
                args, params, sampler=sampler, denoising_steps=steps, attn_impl=impl)
            for b in args.batch:
                key = jax.random.PRNGKey(b)
                if option_sets == [{}] and args.rounds == 1:
                    results = [time_policy(policy, params, b, args.repeats, key)]
                else:
                    results = time_option_sets(policy, params, b, option_sets, args.repeats,
                                               args.rounds, key)
                for opts, t in zip(option_sets, results):
                    rows.append(_row(rows, f"{sampler}-{steps}", impl, b, opts, t))
    sampling = sampling_record(options.replace(attn_impl=None))  # the form is a column
    return {"device": device_label(),
            "policy": dp_label(args.trunk, args.preset, params), "sampling": sampling,
            "attn_impls": list(args.attn_impl), "repeats": args.repeats,
            "rounds": args.rounds, "xla_options": [options_label(o) for o in option_sets],
            "rows": rows}


def _row(rows: list[dict[str, Any]], sampler: str, impl: str, batch: int,
         opts: dict[str, Any], t: dict[str, Any]) -> dict[str, Any]:
    """One table row from a timing `t` (printed as it lands)."""
    label = options_label(opts)
    row = {"sampler": sampler, "attn_impl": impl, "batch": batch, "xla_options": label, **t}
    head = f"{sampler:9s} {impl:7s} batch {batch:6d} {label}:"
    if "error" in t:
        print(f"{head} failed: {t['error']}", flush=True)
        return row
    base = next((r for r in rows if r["sampler"] == sampler and r["batch"] == batch
                 and "error" not in r), None)
    row.update(ms_per_call=1e3 * t["median_s"], windows_per_s=batch / t["median_s"],
               vs_first=(base["median_s"] / t["median_s"]) if base else 1.0)
    print(f"{head} {row['ms_per_call']:9.3f} ms per call (first call {t['first_s']:.1f} s), "
          f"{row['windows_per_s']:10.0f} windows/s, {row['vs_first']:.3f}x", flush=True)
    return row


def to_markdown(result: dict) -> str:
    """Markdown table of `run`'s rows (an XLA-options column where sets other than the
    default were timed)."""
    numerics = sampling_text(result["sampling"])  # the attention form is a column
    first = result["attn_impls"][0]
    sets = result.get("xla_options", ["default"])
    with_opts = sets != ["default"]
    rounds = result.get("rounds", 1)
    calls = f"{result['repeats']} calls" + (f" in each of {rounds} rounds" if rounds > 1 else "")
    opt_head, opt_rule = ("XLA options | ", "---|") if with_opts else ("", "")
    diff_head, diff_rule = (" max \\|Δa\\| vs first |", "---|") if with_opts else ("", "")
    lines = [f"Device {result['device']}, policy {result['policy']} ({numerics}), median of "
             f"{calls}", "",
             f"| sampler | attention | batch | {opt_head}ms per call (median) | ms (min) | "
             f"first call s | windows/s | vs {first}{' ' + sets[0] if with_opts else ''} |"
             f"{diff_head}",
             f"|---|---|---|{opt_rule}---|---|---|---|---|{diff_rule}"]
    for r in result["rows"]:
        opt = f"{r['xla_options']} | " if with_opts else ""
        if "error" in r:
            tail = " – |" if with_opts else ""
            lines.append(f"| {r['sampler']} | {r['attn_impl']} | {r['batch']} | {opt}"
                         f"failed: {r['error'][:120]} | – | – | – | – |{tail}")
            continue
        diff = f" {r['max_abs_diff']:.3g} |" if with_opts else ""
        lines.append(f"| {r['sampler']} | {r['attn_impl']} | {r['batch']} | {opt}"
                     f"{r['ms_per_call']:.3f} | {1e3 * r['min_s']:.3f} | {r['first_s']:.1f} | "
                     f"{r['windows_per_s']:.4g} | {r['vs_first']:.3f}x |{diff}")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.policy", description=__doc__,
                           epilog=cli.EPILOG, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=cli.positive_int, nargs="+", default=[1, 16, 128, 1024, 8192],
                   help="windows per policy call (default 1 16 128 1024 8192)")
    p.add_argument("--repeats", type=cli.positive_int, default=20,
                   help="timed calls per case after the untimed first one (default 20)")
    cli.bench_preset_flag(p, "policy")
    cli.trunk_flag(p)
    cli.add_sampling_flags(p, samplers=["ddim-10"], attn_impls=True, retired_prefix="--")
    cli.retired_flags(p, {"--quick": "now --preset quick"})
    p.add_argument("--xla-options", type=parse_xla_options, nargs="+", default=[{}],
                   metavar="SET",
                   help="sets of XLA compiler options to time, each `default` or "
                        "name=value[,name=value...] (XLA DebugOptions fields, e.g. "
                        "xla_gpu_enable_cublaslt=true), each compiled as its own program in "
                        "this process; a set XLA rejects gives a row with its error "
                        "(default: default)")
    p.add_argument("--rounds", type=cli.positive_int, default=1,
                   help="interleaved rounds of --repeats calls per option set, so that a drift "
                        "in the device's speed falls on every set alike (default 1)")
    p.add_argument("--out", type=Path, default=None, help="folder for bench_policy.{md,json}")
    return p


def main(argv: list[str] | None = None) -> dict:
    """Run, print and (with --out) save the table; returns the result."""
    return benchmark_main("bench_policy", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
