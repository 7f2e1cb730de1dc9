"""Command-line pieces the experiment and benchmark CLIs share: flags, validators, user errors.

Every flag means one thing in every CLI; docs/cli.md lists them all (`EPILOG` points each
`--help` there). Every experiment CLI (`python -m experiments.<name>`) builds its parser from
`parent_parser()` (`--seeds --preset --methods --out --resume --n-envs`); the ones that train
on demos add `add_demo_flags`; every CLI that samples a diffusion policy adds
`add_sampling_flags` (the fields of `wpjax.sampling.SamplingOptions` under their own names).
Numeric flags are checked while parsing (`positive_int`, `nonneg_int`, `positive_float`,
...), and `main` runs under `user_errors_exit`, which shows a `UsageError` (or a
`SystemExit` carrying a message) as one line `prog: error: ...` with exit status 2, no
traceback. The module imports no JAX (the original env's worker processes import the tools).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from wpjax.sampling import ATTN_IMPLS, DTYPES, GELUS, SamplingOptions, parse_sampler

T = TypeVar("T")

EPILOG = "Every flag of every wpjax CLI, and what it means everywhere: docs/cli.md."

# ----------------------------------------------------------------------------- user errors


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose errors are one line, `prog: error: <message>` (exit status 2),
    without the usage block above it (`--help` shows that)."""

    def error(self, message: str) -> NoReturn:  # noqa: D102 - argparse's hook
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (--help lists the "
                     "flags)\n")


class UsageError(Exception):
    """A mistake in a command line or in an input file, not in the code: `user_errors_exit`
    shows it as one line (no traceback) and exits with status 2. Its message names the flag or
    file and the fix."""


@contextlib.contextmanager
def user_errors(what: str, fix: str = "") -> Iterator[None]:
    """Inside, a ValueError or OSError (a bad value or file the user gave) becomes a
    `UsageError` "`what`: <the error>[; `fix`]", e.g. `with user_errors("--data x.npz"):`."""
    try:
        yield
    except UsageError:
        raise
    except (ValueError, OSError) as e:
        text = " ".join(str(e).split()) or type(e).__name__
        raise UsageError(f"{what}: {text}" + (f"; {fix}" if fix else "")) from e


def user_errors_exit(prog: str, fn: Callable[[], T]) -> T:
    """`fn()`, with a `UsageError` or a `SystemExit` that carries a message printed as one
    line `prog: error: <message>` on stderr and exit status 2 (argparse's own status for a bad
    flag). Any other exception is a bug and keeps its traceback."""
    try:
        return fn()
    except UsageError as e:
        message = str(e)
    except SystemExit as e:
        if not isinstance(e.code, str):
            raise
        message = e.code
    print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)
    raise SystemExit(2)


def retired_flags(p: argparse.ArgumentParser, flags: dict[str, str]) -> None:
    """Flags of earlier releases, hidden from `--help`: given one, the parser stops with one
    line saying what replaced it (`flags`: old flag -> e.g. "now --dtype"; CHANGELOG.md)."""
    class Retired(argparse.Action):
        def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                     values: Any, option_string: str | None = None) -> None:
            parser.error(f"{option_string} is retired: {flags[option_string or '']} "
                         "(CHANGELOG.md)")

    for flag in flags:
        p.add_argument(flag, nargs="*", action=Retired, help=argparse.SUPPRESS)


# ----------------------------------------------------------------------------- validators


def _number(s: str, cast: Callable[[str], T], what: str) -> T:
    try:
        return cast(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {s!r}") from None


def positive_int(s: str) -> int:
    """argparse type: an integer >= 1."""
    v = _number(s, int, "an integer >= 1")
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def nonneg_int(s: str) -> int:
    """argparse type: an integer >= 0 (seeds)."""
    v = _number(s, int, "an integer >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def positive_float(s: str) -> float:
    """argparse type: a finite number > 0 (seconds, budgets)."""
    v = _number(s, float, "a number > 0")
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {s}")
    return v


def nonneg_float(s: str) -> float:
    """argparse type: a finite number >= 0."""
    v = _number(s, float, "a number >= 0")
    if not 0 <= v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {s}")
    return v


def sampler_arg(s: str) -> tuple[str, int]:
    """argparse type of `--sampler` / `--samplers`: 'ddim-10' -> ('ddim', 10)."""
    try:
        return parse_sampler(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def csv_list(choices: Sequence[str] | None = None) -> Callable[[str], list[str]]:
    """argparse type: 'a,b' -> ['a', 'b'], each one of `choices` when given."""
    def parse(s: str) -> list[str]:
        items = [x.strip() for x in s.split(",") if x.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"must name at least one, got {s!r}")
        bad = [x for x in items if choices is not None and x not in choices]
        if bad:
            raise argparse.ArgumentTypeError(
                f"unknown {', '.join(map(repr, bad))}; choose from {', '.join(choices or ())}")
        return items

    return parse


# ----------------------------------------------------------------------------- experiment flags


def parent_parser(
    *, default_preset: str = "quick", presets: Sequence[str] = ("quick", "paper"),
    default_seeds: int = 3, default_methods: Sequence[str] = (),
    methods: Sequence[str] | None = None, with_methods: bool = True,
    default_n_envs: int | None = None,
) -> argparse.ArgumentParser:
    """argparse parent with the shared flags; use as `ArgumentParser(parents=[parent_parser()])`.

    `methods`: the valid `--methods` names (checked while parsing; None: any); `with_methods
    =False` leaves `--methods` out (a CLI that runs one method)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("shared experiment flags")
    g.add_argument("--seeds", type=positive_int, default=default_seeds,
                   help=f"training seeds, vmapped in one program (default {default_seeds})")
    g.add_argument("--preset", choices=list(presets), default=default_preset,
                   help=f"hyperparameter preset (default {default_preset})")
    if with_methods:
        names = f": {', '.join(methods)}" if methods else ""
        g.add_argument("--methods", type=csv_list(methods), default=list(default_methods),
                       help=f"comma-separated methods to run{names} (default: "
                            f"{','.join(default_methods) or 'all of the experiment'})")
    g.add_argument("--out", type=Path, default=None,
                   help="run directory (default runs/<experiment>/<timestamp>-<preset>)")
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out (or the latest run of this preset)")
    default = "the preset's" if default_n_envs is None else str(default_n_envs)
    g.add_argument("--n-envs", type=positive_int, default=default_n_envs, dest="n_envs",
                   help=f"parallel evaluation environments (default: {default})")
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
    p.add_argument("--n-demos", type=positive_int, default=None, dest="n_demos",
                   help=n_demos_help)
    p.add_argument("--data-seed", type=nonneg_int, default=0, help=f"seed of the {demos} demos")
    p.add_argument("--eval-seed", type=nonneg_int, default=0, help=eval_seed_help)
    p.add_argument("--steps", type=positive_int, default=None, help=steps_help)
    p.add_argument("--max-seconds", type=nonneg_float, default=None, dest="max_seconds",
                   help="wall-clock budget in seconds: checkpoint and stop before it (0: after "
                        "the first checkpoint; continue with --resume --out DIR)")


def collect_command(data: Path | None, default_name: str, write: Callable[[Path], Any]) -> Path:
    """The `collect` command: `write(path)` the demos to --data (or `default_name` in the
    working directory), refusing to overwrite an existing file."""
    path = Path(data) if data else Path(default_name)
    if path.exists():
        raise UsageError(f"--data {path} exists; choose another --data")
    write(path)
    print(f"wrote {path}")
    return path


def check_seeds(n: int) -> int:
    """Validate a number of seeds (>= 1) given outside the parser (`--seeds` checks itself)."""
    if n < 1:
        raise SystemExit(f"--seeds must be >= 1, got {n}")
    return n


# ----------------------------------------------------------------------------- sampling flags

# flag -> the SamplingOptions fields it sets (`--sampler` sets two)
SAMPLING_FLAGS = {
    "--sampler": ("sampler", "denoising_steps"),
    "--ddim-eta": ("ddim_eta",),
    "--dtype": ("dtype",),
    "--gelu": ("gelu",),
    "--truncate": ("truncate",),
    "--condition-cache": ("condition_cache",),
    "--attn-impl": ("attn_impl",),
}


_NO_GAIN = "removed: it measured no gain (BENCHMARKS.md, \"Sampling options\")"


def add_sampling_flags(p: argparse.ArgumentParser, *, samplers: Sequence[str] | None = None,
                       attn_impls: bool = False, sampler_default: str = "the preset's",
                       retired_prefix: str | None = None) -> None:
    """Add the `wpjax.sampling.SamplingOptions` flags, each under its field's name: --sampler
    (sampler and denoising_steps in one word, e.g. ddim-10), --ddim-eta, --dtype, --gelu,
    --truncate / --no-truncate, --condition-cache / --no-condition-cache, --attn-impl. A flag
    left out keeps the config's (or preset's) value (`sampling_changes`).

    `samplers` (default samplers of a benchmark, e.g. ['ddim-10'], or [] for none):
    `--samplers` takes a list in place of `--sampler`, one program timed per sampler.
    `attn_impls=True`: `--attn-impl` takes a list (default both forms), each timed.
    `retired_prefix` ("--" or "--dp-"): also retire the benchmark tools' earlier sampling
    flags of that prefix (`retired_flags`)."""
    g = p.add_argument_group("sampling options (wpjax.sampling.SamplingOptions; "
                             "BENCHMARKS.md, \"Sampling options\", measures them)")
    if samplers is None:
        g.add_argument("--sampler", type=sampler_arg, default=None, metavar="NAME-STEPS",
                       help="sampler and denoising steps, e.g. ddim-10 or ddpm-100 (default: "
                            f"{sampler_default})")
    else:
        g.add_argument("--samplers", type=sampler_arg, nargs="+" if samplers else "*",
                       default=[parse_sampler(s) for s in samplers], metavar="NAME-STEPS",
                       help="samplers and denoising steps, each timed, e.g. ddim-10 ddpm-100 "
                            f"(default {' '.join(samplers) or 'none'})")
    g.add_argument("--ddim-eta", type=nonneg_float, default=None, dest="ddim_eta",
                   help="DDIM's noise scale, ddim samplers only (default 0: deterministic)")
    g.add_argument("--dtype", choices=list(DTYPES), default=None,
                   help="compute dtype of the policy network while sampling (default float32; "
                        "bfloat16 samples faster on a GPU and changes the numerics)")
    g.add_argument("--gelu", choices=list(GELUS), default=None,
                   help="GELU form of the DP-T / DP-Wavelet network while sampling: tanh, the "
                        "approximation XLA fuses into the matmul on a GPU (default: the trained "
                        "erf form); changes the numerics")
    g.add_argument("--truncate", action=argparse.BooleanOptionalAction, default=None,
                   help="run the network on the n_obs_steps - 1 + n_action_steps tokens the "
                        "executed actions depend on (--no-truncate: all horizon tokens, as DP; "
                        "default: on for a causal DP-T or DP-Wavelet); same actions up to float "
                        "rounding")
    g.add_argument("--condition-cache", action=argparse.BooleanOptionalAction, default=None,
                   dest="condition_cache",
                   help="encode DP-T's observation condition once per policy call "
                        "(--no-condition-cache: at every denoising step, as trained; default: "
                        "on for DP-T); same actions up to float rounding")
    what = ("form of the network's attentions while sampling: einsum (batched matmuls) or "
            "reduce (fused broadcast products; faster at small batches only); same actions "
            "up to float rounding")
    if attn_impls:
        g.add_argument("--attn-impl", nargs="+", choices=list(ATTN_IMPLS),
                       default=list(ATTN_IMPLS), dest="attn_impl",
                       help=f"each {what}; each is timed (default: both)")
    else:
        g.add_argument("--attn-impl", choices=list(ATTN_IMPLS), default=None, dest="attn_impl",
                       help=f"{what} (default: the network's own, einsum)")
    if retired_prefix is not None:
        old = {"precision": _NO_GAIN, "conv-impl": _NO_GAIN, "full-horizon": "now --no-truncate"}
        if retired_prefix != "--":
            old.update({"samplers": "now --samplers", "dtype": "now --dtype",
                        "gelu": "now --gelu", "attn-impl": "now --attn-impl",
                        "no-condition-cache": "now --no-condition-cache"})
        retired_flags(p, {retired_prefix + k: v for k, v in old.items()})


def sampling_changes(args: argparse.Namespace) -> dict[str, Any]:
    """The SamplingOptions fields that `add_sampling_flags`' flags set (flags left out are not
    in it; a list-valued --samplers / --attn-impl is the caller's loop, not a change)."""
    out: dict[str, Any] = {}
    if getattr(args, "sampler", None) is not None:
        out["sampler"], out["denoising_steps"] = args.sampler
    for field in ("ddim_eta", "dtype", "gelu", "truncate", "condition_cache", "attn_impl"):
        value = getattr(args, field, None)
        if value is not None and not isinstance(value, list):
            out[field] = value
    return out


def given_sampling_flags(args: argparse.Namespace) -> str:
    """The sampling flags given, as typed ('--sampler ddpm-100 --ddim-eta 0.5'), to name them in
    an error; 'the sampling flags' when none is."""
    words = []
    for flag, fields in SAMPLING_FLAGS.items():
        value = getattr(args, fields[0], None)
        if value is None or isinstance(value, list):
            continue
        if flag == "--sampler":
            words.append(f"--sampler {value[0]}-{value[1]}")
        elif isinstance(value, bool):
            words.append(flag if value else f"--no-{flag[2:]}")
        else:
            words.append(f"{flag} {value}")
    return " ".join(words) or "the sampling flags"


def sampling_options(args: argparse.Namespace, base: SamplingOptions | None = None,
                     **fields: Any) -> SamplingOptions:
    """`base` (default SamplingOptions()) with `fields` and the sampling flags given in `args`;
    a combination SamplingOptions rejects is a `UsageError` naming the flags."""
    base = SamplingOptions() if base is None else base
    with user_errors(given_sampling_flags(args)):
        return base.replace(**fields, **sampling_changes(args))


def trunk_flag(p: argparse.ArgumentParser) -> None:
    """Add `--trunk` (dest `trunk`): which diffusion policy the throughput benchmarks put in
    the loop (`experiments.bench.harness.DP_TRUNKS`)."""
    p.add_argument("--trunk", choices=["dp-t", "dp-wavelet"], default="dp-t",
                   help="diffusion policy in the loop: DP-T (default) or DP-Wavelet, each at "
                        "the --preset's size (paper: the paper's Push-T size)")


TRAIN_TRUNKS = ("MinGPT", "WaveletNet", "DP-T", "DP-Wavelet")  # the train-step cases' trunks


def trunks_flag(p: argparse.ArgumentParser, names: Sequence[str] = TRAIN_TRUNKS) -> None:
    """Add a benchmark tool's `--trunks NAME...` (dest `trunks`): the train-step cases to run,
    a subset of `names` (default: all)."""
    p.add_argument("--trunks", nargs="+", choices=list(names), default=None, metavar="TRUNK",
                   help=f"trunks to run, a subset of {' '.join(names)} (default: all)")


def bench_preset_flag(p: argparse.ArgumentParser, what: str = "configs") -> None:
    """Add a benchmark tool's `--preset {paper,quick}` (default paper): the paper's sizes or
    tiny ones for a CPU check."""
    p.add_argument("--preset", choices=["paper", "quick"], default="paper",
                   help=f"paper (default): the paper's {what}; quick: tiny {what} (a CPU check)")
