"""Command-line pieces the experiment and benchmark CLIs share: flags, validators, progress.

Every experiment CLI (`python -m experiments.<name>`) builds its parser from `parent_parser()`
(`--seeds --preset --methods --out --resume --n-envs`); the ones that train on demos add
`add_demo_flags`. The diffusion-sampling flags of the benchmark tools (`numerics_flags`,
`trunk_flag`) and the words their tables use for them (`numerics_label`) live here too, so
that a tool's parser imports no JAX (the original env's worker processes import the tool).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

# ----------------------------------------------------------------------------- experiment flags


def parent_parser(
    *, default_preset: str = "quick", presets: Sequence[str] = ("quick", "paper"),
    default_seeds: int = 3, default_methods: Sequence[str] = (), default_n_envs: int | None = None,
) -> argparse.ArgumentParser:
    """argparse parent with the shared flags; use as `ArgumentParser(parents=[parent_parser()])`."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("shared experiment flags")
    g.add_argument("--seeds", type=int, default=default_seeds,
                   help=f"training seeds, vmapped in one program (default {default_seeds})")
    g.add_argument("--preset", choices=list(presets), default=default_preset,
                   help=f"hyperparameter preset (default {default_preset})")
    g.add_argument("--methods", type=_csv_list, default=list(default_methods),
                   help="comma-separated methods to run (default: all of the experiment)")
    g.add_argument("--out", type=Path, default=None,
                   help="run directory (default runs/<experiment>/<timestamp>-<preset>)")
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out (or the latest run of this preset)")
    g.add_argument("--n-envs", type=int, default=default_n_envs, dest="n_envs",
                   help="parallel evaluation environments (default: the preset's)")
    return p


def add_demo_flags(
    p: argparse.ArgumentParser, *, demos: str, default_data: str, n_demos_help: str,
    eval_seed_help: str, steps_help: str,
) -> None:
    """Add the flags of an experiment that trains on demos (Push-T, kitchen) to `p`: the
    `run|collect` command, --data, --n-demos, --data-seed, --eval-seed, --steps and
    --max-seconds. `demos` names them in the help ("expert", "scripted")."""
    p.add_argument("command", nargs="?", choices=["run", "collect"], default="run",
                   help="run (default): collect-if-missing, train, evaluate, report; "
                        f"collect: only write the {demos} demos to --data")
    p.add_argument("--data", type=Path, default=None,
                   help=f"demo .npz to train on (collected there if missing; default "
                        f"{default_data})")
    p.add_argument("--n-demos", type=int, default=None, dest="n_demos", help=n_demos_help)
    p.add_argument("--data-seed", type=int, default=0, help=f"seed of the {demos} demos")
    p.add_argument("--eval-seed", type=int, default=0, help=eval_seed_help)
    p.add_argument("--steps", type=int, default=None, help=steps_help)
    p.add_argument("--max-seconds", type=float, default=None, dest="max_seconds",
                   help="wall-clock budget: checkpoint and stop before it (continue with "
                        "--resume --out DIR)")


def collect_command(data: Path | None, default_name: str, write: Callable[[Path], Any]) -> Path:
    """The `collect` command: `write(path)` the demos to --data (or `default_name` in the
    working directory), refusing to overwrite an existing file."""
    path = Path(data) if data else Path(default_name)
    if path.exists():
        raise SystemExit(f"{path} exists; choose another --data")
    write(path)
    print(f"wrote {path}")
    return path


def check_seeds(n: int) -> int:
    """Validate --seeds (>= 1)."""
    if n < 1:
        raise SystemExit(f"--seeds must be >= 1, got {n}")
    return n


# ----------------------------------------------------------------------------- validators


def _csv_list(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def positive_int(s: str) -> int:
    """argparse type: an integer >= 1."""
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def sampler_arg(s: str) -> tuple[str, int]:
    """argparse type of a diffusion sampler flag: 'ddim-10' -> ('ddim', 10)."""
    name, _, steps = s.partition("-")
    if name not in ("ddim", "ddpm") or not steps.isdigit() or int(steps) < 1:
        raise argparse.ArgumentTypeError(f"sampler must look like ddim-10 or ddpm-100, got {s!r}")
    return name, int(steps)


# ----------------------------------------------------------------------------- sampling flags


def numerics_flags(p: argparse.ArgumentParser, prefix: str = "--", *,
                   attn_impls: bool = False) -> None:
    """Add `{prefix}precision`, `{prefix}dtype`, `{prefix}gelu`, `{prefix}full-horizon`,
    `{prefix}no-condition-cache`, `{prefix}conv-impl` and `{prefix}attn-impl` (dests
    `precision`, `dtype`, `gelu`, `full_horizon`, `no_condition_cache`, `conv_impl`,
    `attn_impl`): a DP network's matmul algorithm, compute dtype, GELU form, sampled tokens,
    condition encoding, convolution form and attention form at sampling time.
    `attn_impls=True`: `{prefix}attn-impl` takes one or more forms (a list, default both) for
    a benchmark that times each."""
    p.add_argument(f"{prefix}precision", default=None, dest="precision", metavar="PRESET",
                   help="matmul algorithm of the policy network at sampling time, a "
                        "jax.lax.DotAlgorithmPreset name such as BF16_BF16_F32 (default: JAX's "
                        "own, TF32 on recent NVIDIA GPUs); changes the policy's numerics")
    p.add_argument(f"{prefix}dtype", default=None, dest="dtype", metavar="DTYPE",
                   choices=["float32", "bfloat16"],  # diffusion.INFERENCE_DTYPES
                   help="compute dtype of the policy network at sampling time, e.g. bfloat16 "
                        "(DiffusionConfig.inference_dtype; default float32); changes the "
                        "policy's numerics")
    p.add_argument(f"{prefix}gelu", default=None, dest="gelu",
                   choices=["erf", "tanh"],  # wpjax.nn.blocks.GELUS
                   help="GELU form of the DP-T or DP-Wavelet network at sampling time: tanh, the "
                        "approximation XLA fuses into the matmul on a GPU "
                        "(DiffusionConfig.inference_gelu; default: the trained erf form); "
                        "changes the policy's numerics")
    p.add_argument(f"{prefix}full-horizon", action="store_true", dest="full_horizon",
                   help="denoise all horizon tokens, as DP (DiffusionConfig.inference_truncate"
                        "=False); by default a causal DP-T or DP-Wavelet runs its network on the "
                        "first n_obs_steps - 1 + n_action_steps tokens only, which the executed "
                        "actions depend on (same actions up to float rounding)")
    p.add_argument(f"{prefix}no-condition-cache", action="store_true", dest="no_condition_cache",
                   help="encode DP-T's whole condition memory at every denoising step, as "
                        "trained (DiffusionConfig.inference_cache_condition=False); by default "
                        "the observations' cross-attention keys and values are computed once "
                        "per policy call and each step encodes only the time token (same "
                        "actions up to float rounding)")
    p.add_argument(f"{prefix}conv-impl", default=None, dest="conv_impl",
                   choices=["conv", "matmul"],  # wpjax.lifting.CONV_IMPLS
                   help="form of DP-Wavelet's convolutions at sampling time: conv (one "
                        "lax.conv_general_dilated each) or matmul (one matmul of the shifted "
                        "copies; DiffusionConfig.inference_conv_impl; default: the trunk's own, "
                        "matmul); same actions up to float rounding")
    forms = ["einsum", "reduce"]  # wpjax.nn.blocks.ATTN_IMPLS
    what = ("form of the DP-T or DP-Wavelet network's attentions at sampling time: einsum "
            "(batched matmuls over batch and heads) or reduce (fused broadcast products in "
            "float32, no transposes; faster at small batches only; "
            "DiffusionConfig.inference_attn_impl); same actions up to float rounding")
    if attn_impls:
        p.add_argument(f"{prefix}attn-impl", nargs="+", default=forms, dest="attn_impl",
                       choices=forms, help=f"each {what}; each is timed (default: both)")
    else:
        p.add_argument(f"{prefix}attn-impl", default=None, dest="attn_impl", choices=forms,
                       help=f"{what}; default: the trunk's own, einsum")


NUMERICS = ("precision", "dtype", "gelu", "full_horizon", "condition_cache", "conv_impl",
            "attn_impl")


def sampling_numerics(args: argparse.Namespace) -> dict[str, Any]:
    """`numerics_flags`' values as the keywords of `experiments.bench.harness.dp_policy` and
    `numerics_label` (`NUMERICS`), which the benchmarks also record in their JSON."""
    return {"precision": args.precision, "dtype": args.dtype, "gelu": args.gelu,
            "full_horizon": args.full_horizon, "condition_cache": not args.no_condition_cache,
            "conv_impl": args.conv_impl, "attn_impl": args.attn_impl}


def numerics_label_of(result: dict[str, Any]) -> str:
    """`numerics_label` of the `NUMERICS` a benchmark's JSON recorded (older files lack some:
    their defaults apply)."""
    return numerics_label(**{k: result[k] for k in NUMERICS if k in result})


def sampling_words(gelu: str | None = None, full_horizon: bool = False,
                   condition_cache: bool = True, conv_impl: str | None = None,
                   attn_impl: str | None = None) -> list[str]:
    """Words for the sampling options that differ from the network as sampled by default
    (GELU form, sampled tokens, condition encoding, convolution and attention forms); empty
    when none does."""
    return [w for w in (gelu and f"{gelu} GELU", full_horizon and "all horizon tokens",
                        not condition_cache and "condition encoded every step",
                        conv_impl and f"{conv_impl}-form convolutions",
                        attn_impl and f"{attn_impl}-form attention") if w]


def numerics_label(precision: str | None = None, dtype: str | None = None,
                   gelu: str | None = None, full_horizon: bool = False,
                   condition_cache: bool = True, conv_impl: str | None = None,
                   attn_impl: str | None = None) -> str:
    """'matmuls default, float32'-style words for a DP network's sampling numerics."""
    return ", ".join([f"matmuls {precision or 'default'}", dtype or "float32",
                      *sampling_words(gelu, full_horizon, condition_cache, conv_impl,
                                      attn_impl)])


def trunk_flag(p: argparse.ArgumentParser, flag: str) -> None:
    """Add `flag` (dest `trunk`): which diffusion policy the throughput benchmarks put in
    the loop (`experiments.bench.harness.DP_TRUNKS`)."""
    p.add_argument(flag, choices=["dp-t", "dp-wavelet"], default="dp-t", dest="trunk",
                   help="diffusion policy in the loop: DP-T (default) or DP-Wavelet, each at "
                        "the paper's Push-T size (or the quick one)")


# ----------------------------------------------------------------------------- progress


def progress(iterable: Iterable[Any] | None = None, *, desc: str = "", total: int | None = None,
             enabled: bool = True, **kw: Any) -> Any:
    """tqdm bar on stderr (disabled when `enabled` is False or WPJAX_NO_TQDM=1)."""
    from tqdm.auto import tqdm

    disable = (not enabled) or os.environ.get("WPJAX_NO_TQDM") == "1"
    return tqdm(iterable, desc=desc, total=total, disable=disable, dynamic_ncols=True,
                file=sys.stderr, **kw)
