"""Search for a Push-T quick preset that learns within the README's CPU budget.

    python -m experiments.bench.quick_search --list                      # the grid
    python -m experiments.bench.quick_search --cost                      # every candidate's cost
    python -m experiments.bench.quick_search --cost --only h16-w64 quick
    python -m experiments.bench.quick_search --train --only h16-w64 --out runs/quick_search
    python -m experiments.bench.quick_search --train --max-seconds 520 --resume --out DIR
    python -m experiments.bench.quick_search --end-to-end --only h16-w64

Each candidate is an `experiments.pusht.PushTPreset` (trunks, horizon, demos, steps, batch,
learning-rate schedule, evaluation envs) for both methods, DP-T and DP-Wavelet, trained for
the same steps on the same demos; `quick` is `experiments.pusht.quick()` itself, the baseline.

`--cost` measures, in one process, what the README command (`python -m experiments.pusht`)
spends on each candidate and on `quick` beside it: the expert collection (in a fresh child
process, imports included), and per method the seeds' init, the compile of the train chunk,
the first validation loss (compile + run), the first evaluation (compile + run), then the
time of one chunk and of one evaluation (medians of rounds that time every candidate and
method in turn, so that the machine's load, shared with other jobs, shifts them alike). It sums
them into the command's time, takes its ratio to `quick`'s, and scales `--baseline-seconds`
(quick's README time, install included) by it to say whether the candidate fits
`--budget-seconds`. The sum leaves out the report (tables, plots, GIFs); `--end-to-end` times
the whole command for a candidate instead, demo collection included.

`--train` trains both methods with `wpjax.train.fit` and evaluates the EMA params with
`experiments.pusht.evaluate_method` (the same random + protocol starts at every point) at
`--points` evenly spaced steps: a learning curve, per seed. It writes `<out>/<name>/curve.json`
after every point, `<out>/<name>/curves.png`, and for every candidate found in `--out`
`<out>/search.json`, `<out>/search.md` and `<out>/curves.png`. `--max-seconds` stops before
the budget (a checkpoint, the points so far); `--resume` goes on from there.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import functools
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from envs import pusht as P
from experiments import pusht
from experiments.pusht import METHOD_NAMES, PushTPreset, evaluate_method, load_or_collect
from wpjax import data as wdata
from wpjax.algos import diffusion
from wpjax.algos.base import param_count
from wpjax.nn import DPWaveletConfig, TDiffConfig
from wpjax.train import TrainConfig, fit, make_train

REPO = Path(__file__).resolve().parents[2]
METHODS = tuple(METHOD_NAMES)  # ("dp_t", "dp_wavelet")
LOG_EVERY = 100  # steps per compiled train chunk (as experiments.pusht.quick)


# ----------------------------------------------------------------------------- the grid


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One point of the grid: a Push-T preset for both methods and why it is in the grid."""

    preset: PushTPreset
    why: str

    @property
    def name(self) -> str:
        """The preset's name, the candidate's key in `GRID` and its directory in `--out`."""
        return self.preset.name


def candidate(
    name: str, *, n_demos: int, n_emb: int, n_layer: int, n_head: int, horizon: int,
    n_action_steps: int, steps: int, batch_size: int, lr: float, warmup: int,
    n_levels: int | None = None, weight_decay: float = 1e-3, n_eval_envs: int = 64,
    n_protocol: int = 50, expert_batch: int = 8, log_every: int = LOG_EVERY,
) -> PushTPreset:
    """A quick-style preset: DP-T and DP-Wavelet of one size (`n_emb` wide, `n_layer` layers;
    DP-Wavelet has `n_levels` lifting levels, by default the official floor(n_layer / 2) + 1;
    each level runs two decoder layers, its splitter and its fuser), 2 observation steps,
    AdamW with linear warmup then cosine decay to 0, DP's EMA, DDIM-10 on `n_eval_envs`
    random + `n_protocol` protocol starts per seed; `log_every` steps per compiled chunk."""
    trunk = dict(horizon=horizon, n_obs_steps=2, n_layer=n_layer, n_head=n_head, n_emb=n_emb)
    horizons = dict(horizon=horizon, n_obs_steps=2, n_action_steps=n_action_steps)
    base = diffusion.pusht()
    dp_t = dataclasses.replace(base, trunk=TDiffConfig.quick(**trunk), **horizons)
    dp_w = dataclasses.replace(base, trunk=DPWaveletConfig.quick(**trunk, n_levels=n_levels),
                               **horizons)
    train = dataclasses.replace(
        TrainConfig.quick(), steps=steps, batch_size=batch_size, lr=lr, warmup=warmup,
        cosine=True, weight_decay=weight_decay, ema=True, log_every=min(log_every, steps),
        ckpt_every=steps, val_fraction=0.0)
    return PushTPreset(name=name, n_demos=n_demos,
                       policies=(("dp_t", dp_t), ("dp_wavelet", dp_w)), train=train,
                       n_eval_envs=n_eval_envs, n_protocol=n_protocol, eval_sampler="ddim",
                       eval_steps=10, expert_batch=expert_batch, n_record=2)


def _grid() -> dict[str, Candidate]:
    # The cost of a candidate on the 2-core CPU is, in order: its evaluations, DP-Wavelet's
    # train steps, the compiles, the demo collection (each batch of 8 demos), DP-T's steps.
    # Horizon 16 makes DP-Wavelet's step 3.6x slower than at 8 (`--cost`), so the grid keeps
    # horizon 8 with 4 action steps, 32 random + 50 protocol starts, and one lifting level.
    base = dict(n_layer=2, n_head=4, horizon=8, n_action_steps=4, batch_size=64, lr=1e-3,
                warmup=100, n_eval_envs=32)
    cands = [
        Candidate(pusht.quick(), "the README's preset today (baseline)"),
        Candidate(candidate("w64-lv1", n_demos=50, n_emb=64, n_levels=1, steps=1500, **base),
                  "twice quick's width, one lifting level (DP-Wavelet runs 2 decoder layers, "
                  "as DP-T), 50 demos, 1500 steps"),
        Candidate(candidate("w64-lv1-d24", n_demos=24, n_emb=64, n_levels=1, steps=1500,
                            **base),
                  "w64-lv1 on quick's 24 demos (a shorter collection)"),
        Candidate(candidate("w64-lv1-3k", n_demos=50, n_emb=64, n_levels=1, steps=3000, **base),
                  "w64-lv1 with twice the steps: what steps buy (over the CPU budget)"),
        Candidate(candidate("w96-lv1", n_demos=50, n_emb=96, n_levels=1, steps=1000, **base),
                  "width over steps: 96 wide, 1000 steps"),
        Candidate(candidate("w128-L4-6k", n_demos=100, n_emb=128, n_layer=4, n_head=4,
                            horizon=16, n_action_steps=8, steps=6000, batch_size=128,
                            lr=5e-4, warmup=300),
                  "a reference far over the CPU budget: does a mid-size DP-T learn Push-T "
                  "in 6k steps? (DP's horizon, 4 layers, DP-Wavelet 3 levels)"),
    ]
    return {c.name: c for c in cands}


GRID: dict[str, Candidate] = _grid()


def select(names: Sequence[str] | None, grid: Mapping[str, Candidate] = GRID) -> list[Candidate]:
    """The candidates named by `--only` (all of `grid` when None or empty), in `grid` order."""
    if not names:
        return list(grid.values())
    unknown = [n for n in names if n not in grid]
    if unknown:
        raise SystemExit(f"--only: unknown candidates {unknown}; choose from {list(grid)}")
    return [grid[n] for n in grid if n in names]


def curve_steps(steps: int, n_points: int, log_every: int) -> list[int]:
    """`n_points` evaluation steps spread evenly over `steps` (the last is `steps`), each a
    multiple of `log_every` (the chunk `fit` runs), so each stop costs no extra compile."""
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    chunks = steps // log_every
    if steps % log_every or chunks < n_points:
        raise ValueError(f"steps={steps} must be a multiple of log_every={log_every} with at "
                         f"least n_points={n_points} chunks; pass fewer --points")
    return sorted({log_every * round(chunks * (i + 1) / n_points) for i in range(n_points)})


def eval_policy(cfg: diffusion.DiffusionConfig, preset: PushTPreset):
    """The policy `experiments.pusht` evaluates for `cfg`: the preset's sampler, steps, dtype
    and (for trunks that have one) GELU form. One object per distinct config in a process, so
    that `wpjax.evaluate`'s compiled rollout (cached per env and policy object) is reused by
    every evaluation of it."""
    gelu = preset.eval_gelu if hasattr(cfg.trunk, "gelu") else None
    return _policy(dataclasses.replace(
        cfg, sampler=preset.eval_sampler, num_inference_steps=preset.eval_steps,
        inference_dtype=preset.eval_dtype, inference_gelu=gelu))


@functools.cache
def _policy(cfg: diffusion.DiffusionConfig):
    return diffusion.make_policy(cfg)


@functools.cache
def shared_env() -> P.PushT:
    """The Push-T env of this process's learning curves (one, so its programs compile once)."""
    return P.PushT()


def describe(preset: PushTPreset) -> dict[str, Any]:
    """The knobs of `preset` that the search varies, as one flat dict (tables, JSON)."""
    cfg = preset.policy_config("dp_t")
    t = preset.train
    return {"n_demos": preset.n_demos, "n_emb": cfg.trunk.n_emb, "n_layer": cfg.trunk.n_layer,
            "n_head": cfg.trunk.n_head,
            "wavelet_levels": preset.policy_config("dp_wavelet").trunk.levels,
            "horizon": cfg.horizon,
            "n_action_steps": cfg.n_action_steps, "steps": t.steps, "batch_size": t.batch_size,
            "lr": t.lr, "warmup": t.warmup, "cosine": t.cosine, "weight_decay": t.weight_decay,
            "ema": t.ema, "n_eval_envs": preset.n_eval_envs, "n_protocol": preset.n_protocol,
            "sampler": f"{preset.eval_sampler}-{preset.eval_steps}",
            "expert_batch": preset.expert_batch}


# ----------------------------------------------------------------------------- files


def demo_path(data_dir: Path, n_demos: int, data_seed: int) -> Path:
    """Where `experiments.pusht` keeps `n_demos` expert demos of `data_seed` under `data_dir`."""
    return Path(data_dir) / f"expert-{n_demos}-seed{data_seed}.npz"


def load_demos(data_dir: Path, preset: PushTPreset, data_seed: int) -> wdata.EpisodeDataset:
    """The preset's demos (collected with its expert batch when missing)."""
    return load_or_collect(demo_path(data_dir, preset.n_demos, data_seed), preset.n_demos,
                           seed=data_seed, batch=preset.expert_batch)


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, np.ndarray | np.generic) or hasattr(x, "__array__"):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def save_json(path: Path, obj: Any) -> Path:
    """Write `obj` as indented JSON (atomically: a kill never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=1) + "\n")
    os.replace(tmp, path)
    return path


def run_info() -> dict[str, Any]:
    """Commit, device, host and UTC date of this process (for the JSON files)."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, check=True,
                                capture_output=True, text=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                    cwd=REPO, capture_output=True, text=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", False
    dev = jax.devices()[0]
    return {"commit": commit + ("+dirty" if dirty else ""), "backend": jax.default_backend(),
            "device": getattr(dev, "device_kind", str(dev)), "cpus": os.cpu_count(),
            "host": platform.node(),
            "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")}


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A Markdown table of `rows` (dicts) in `columns`; floats with 3 significant decimals."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.3f}".rstrip("0")
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- --cost


def collect_seconds(n_demos: int, expert_batch: int, data_seed: int, data_dir: Path) -> float:
    """Wall time of a fresh Python process that imports experiments.pusht and collects
    `n_demos` expert demos (what the README command spends before training). The demos land
    in `data_dir` when it lacks them, so training reuses them."""
    target = demo_path(data_dir, n_demos, data_seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / target.name
        code = ("import sys; from pathlib import Path; from experiments.pusht import "
                "load_or_collect; load_or_collect(Path(sys.argv[1]), int(sys.argv[2]), "
                "seed=int(sys.argv[3]), batch=int(sys.argv[4]), progress=False)")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code, str(path), str(n_demos), str(data_seed),
                        str(expert_batch)], cwd=REPO, check=True)
        seconds = time.perf_counter() - t0
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(path, target)
    return seconds


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


def measure_cost(
    cands: Sequence[Candidate], datasets: Mapping[str, wdata.EpisodeDataset], *, seeds: int,
    repeats: int, eval_repeats: int, eval_seed: int = 0, methods: Sequence[str] = METHODS,
    log: Callable[[str], None] = lambda s: None,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Per candidate and method: params, init_s, compile_s, val_s (first validation loss:
    compile + run), eval_first_s (compile + run), chunk_s and eval_s (medians of `repeats`
    and `eval_repeats` rounds, each round timing every candidate and method in turn, so that
    a change of the machine's load shifts them all alike), step_ms, eval_compile_s, fit_s.

    Everything is compiled first, then timed round by round. Each candidate gets its own env
    (its first evaluation compiles the reset program, as the README command's first method
    does). The train states are the seeds' fresh ones: a step's time does not depend on the
    values."""
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in range(seeds)])
    key = jax.random.PRNGKey(eval_seed)
    live: dict[tuple[str, str], dict[str, Any]] = {}
    rows: dict[str, dict[str, dict[str, Any]]] = {c.name: {} for c in cands}
    for cand in cands:
        preset, env = cand.preset, P.PushT()
        for method in methods:
            log(f"[{cand.name}] {METHOD_NAMES[method]}: compiling the train chunk ...")
            cfg = preset.policy_config(method)
            trainer = make_train(diffusion.make_policy(cfg), preset.train, datasets[cand.name])
            states, init_s = _timed(lambda t=trainer: t.init_states(keys))
            t0 = time.perf_counter()
            run, _ = trainer.compile_train_chunks(states, preset.train.log_every)
            compile_s = time.perf_counter() - t0
            (states, _), _ = _timed(lambda r=run, s=states: r(s))  # first run: allocations
            _, val_s = _timed(lambda t=trainer, s=states: t.val_losses(s))
            lv = {"run": run, "states": states, "trainer": trainer, "env": env,
                  "policy": eval_policy(cfg, preset), "preset": preset}
            log(f"[{cand.name}] {METHOD_NAMES[method]}: compiling the evaluation ...")
            eval_first_s = _eval_once(lv, key)
            live[cand.name, method] = lv
            rows[cand.name][method] = {
                "params": param_count(jax.tree.map(lambda x: x[0], states.params["net"])),
                "init_s": init_s, "compile_s": compile_s, "val_s": val_s,
                "eval_first_s": eval_first_s, "chunk_s_all": [], "eval_s_all": []}
    for rnd in range(repeats):
        log(f"timing round {rnd + 1}/{repeats} of the train chunks ...")
        for (name, method), lv in live.items():
            (lv["states"], _), dt = _timed(lambda lv=lv: lv["run"](lv["states"]))
            rows[name][method]["chunk_s_all"].append(dt)
    for rnd in range(eval_repeats):
        log(f"timing round {rnd + 1}/{eval_repeats} of the evaluations ...")
        for (name, method), lv in live.items():
            rows[name][method]["eval_s_all"].append(_eval_once(lv, key))
    for cand in cands:
        chunk, steps = cand.preset.train.log_every, cand.preset.train.steps
        for r in rows[cand.name].values():
            r["chunk_s"] = float(np.median(r["chunk_s_all"]))
            r["step_ms"] = 1e3 * r["chunk_s"] / chunk
            r["eval_s"] = float(np.median(r["eval_s_all"])) if r["eval_s_all"] else math.nan
            r["eval_compile_s"] = r["eval_first_s"] - r["eval_s"]
            r["fit_s"] = (r["init_s"] + r["compile_s"] + r["val_s"]
                          + math.ceil(steps / chunk) * r["chunk_s"])
    return rows


def _eval_once(lv: Mapping[str, Any], key: jax.Array) -> float:
    """Seconds of one `evaluate_method` call of a live (compiled) candidate and method."""
    preset = lv["preset"]
    params = lv["trainer"].eval_params(lv["states"])
    t0 = time.perf_counter()
    evaluate_method(lv["env"], lv["policy"], params, preset, n_envs=preset.n_eval_envs, key=key)
    return time.perf_counter() - t0


def estimate(rows: Mapping[str, Mapping[str, float]], collect_s: float) -> float:
    """The README command's wall time from the measured parts: collection + per method
    (fit: init, compile, every chunk, one validation; evaluation: compile + run)."""
    return collect_s + sum(r["fit_s"] + r["eval_first_s"] for r in rows.values())


def scaled(estimate_s: float, baseline_estimate_s: float, baseline_s: float,
           install_s: float) -> float:
    """A candidate's README wall time, install included, on the machine where the baseline's
    command took `baseline_s` (install included): the baseline's command time scaled by the
    ratio of the two estimates measured in one process."""
    return (baseline_s - install_s) * estimate_s / baseline_estimate_s + install_s


def cost_rows(results: Sequence[Mapping[str, Any]], *, baseline: str, baseline_s: float,
              install_s: float, budget_s: float) -> list[dict[str, Any]]:
    """One table row per candidate and method of `--cost`'s results (the estimate and its
    scaled form repeat on both of a candidate's rows)."""
    base = {r["name"]: r for r in results}.get(baseline)
    out = []
    for res in results:
        total = (scaled(res["estimate_s"], base["estimate_s"], baseline_s, install_s)
                 if base else math.nan)
        for method, r in res["methods"].items():
            out.append({"candidate": res["name"], "method": METHOD_NAMES[method],
                        "params": r["params"], "compile s": r["compile_s"],
                        "step ms": r["step_ms"], "fit s": r["fit_s"],
                        "eval compile s": r["eval_compile_s"], "eval run s": r["eval_s"],
                        "collect s": res["collect_s"], "command s": res["estimate_s"],
                        f"x {baseline}": (res["estimate_s"] / base["estimate_s"]
                                          if base else math.nan),
                        "README s": total,
                        "fits": "" if math.isnan(total) else
                        ("yes" if total <= budget_s else "no")})
    return out


def cost_columns(baseline: str) -> tuple[str, ...]:
    """Columns of `cost_rows`."""
    return ("candidate", "method", "params", "compile s", "step ms", "fit s",
            "eval compile s", "eval run s", "collect s", "command s", f"x {baseline}",
            "README s", "fits")


BASELINE = "quick"


def run_cost(cands: Sequence[Candidate], args: argparse.Namespace) -> dict[str, Any]:
    """`--cost` for `cands` (and the baseline `quick`, always measured alongside): measure in
    this process, write `<out>/cost.json` and `<out>/cost.md`, print the table."""
    if BASELINE not in [c.name for c in cands]:
        cands = [GRID[BASELINE], *cands]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    collect: dict[str, float] = {}
    datasets = {}
    for cand in cands:
        preset = cand.preset
        ckey = f"{preset.n_demos}x{preset.expert_batch}"
        if args.collect_seconds is not None:
            collect[ckey] = args.collect_seconds
        elif ckey not in collect:
            print(f"[{cand.name}] timing the collection of {preset.n_demos} demos in a fresh "
                  "process ...", flush=True)
            collect[ckey] = collect_seconds(preset.n_demos, preset.expert_batch,
                                            args.data_seed, args.data_dir)
        datasets[cand.name] = load_demos(args.data_dir, preset, args.data_seed)
    rows = measure_cost(cands, datasets, seeds=args.seeds, repeats=args.repeats,
                        eval_repeats=args.eval_repeats, eval_seed=args.eval_seed,
                        methods=args.methods, log=lambda s: print(s, flush=True))
    results = []
    for cand in cands:
        ckey = f"{cand.preset.n_demos}x{cand.preset.expert_batch}"
        results.append({"name": cand.name, "why": cand.why, "preset": describe(cand.preset),
                        "collect_s": collect[ckey],
                        "estimate_s": estimate(rows[cand.name], collect[ckey]),
                        "methods": rows[cand.name]})
    table = markdown_table(
        cost_rows(results, baseline=BASELINE, baseline_s=args.baseline_seconds,
                  install_s=args.install_seconds, budget_s=args.budget_seconds),
        cost_columns(BASELINE))
    report = {"seeds": args.seeds, "repeats": args.repeats, "eval_repeats": args.eval_repeats,
              "baseline": BASELINE, "baseline_s": args.baseline_seconds,
              "install_s": args.install_seconds, "budget_s": args.budget_seconds,
              "results": results, "run": run_info()}
    save_json(out / "cost.json", report)
    (out / "cost.md").write_text(
        "# Push-T quick-preset candidates: cost\n\n" + table
        + f"\n`command s`: the README command's time on this machine now, from its parts: "
          f"demo collection (a fresh process) and per method init, train-chunk compile, "
          f"every chunk, one validation, evaluation (compile + run); the report (plots, GIFs) "
          f"is left out. `x {BASELINE}`: its ratio to `{BASELINE}`'s, measured in the same "
          f"process, chunks and evaluations timed in interleaved rounds. `README s`: "
          f"{BASELINE}'s README time ({args.baseline_seconds:.0f} s, install included) "
          f"scaled by that ratio (the install, {args.install_seconds:.0f} s, not scaled); "
          f"`fits`: within {args.budget_seconds:.0f} s.\n")
    print(table, flush=True)
    return report


# ----------------------------------------------------------------------------- --train


class Budget:
    """Wall-clock budget of one invocation (`--max-seconds`; None: unlimited)."""

    def __init__(self, max_seconds: float | None):
        self.deadline = None if max_seconds is None else time.monotonic() + max_seconds

    def remaining(self) -> float:
        """Seconds left (inf when unlimited)."""
        return math.inf if self.deadline is None else self.deadline - time.monotonic()


def _last_loss(metrics_path: Path, step: int) -> float | None:
    """Mean training loss of the last `metrics.jsonl` record at or before `step`."""
    if not metrics_path.exists():
        return None
    loss = None
    for line in metrics_path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("step", math.inf) <= step:
            loss = rec.get("loss")
    return loss


def fingerprint(preset: PushTPreset, seeds: Sequence[int], eval_seed: int, data_seed: int,
                n_points: int) -> str:
    """What a curve depends on; `--resume` refuses a curve file made with another."""
    return repr((preset, list(seeds), eval_seed, data_seed, n_points))


def train_candidate(
    cand: Candidate, *, out: Path, data_dir: Path, seeds: Sequence[int], n_points: int,
    budget: Budget, resume: bool, eval_seed: int = 0, data_seed: int = 0,
    eval_reserve_s: float = 120.0, methods: Sequence[str] = METHODS,
) -> dict[str, Any]:
    """Train and evaluate `cand`'s methods at `n_points` steps; returns the curve record
    (also `<out>/<name>/curve.json`, rewritten after every point). Stops (checkpointed) when
    `budget` runs short; `finished` says whether every method reached its last point."""
    preset = cand.preset
    cdir = Path(out) / cand.name
    curve_file = cdir / "curve.json"
    fp = fingerprint(preset, seeds, eval_seed, data_seed, n_points)
    record: dict[str, Any] | None = None
    if resume and curve_file.exists():
        record = json.loads(curve_file.read_text())
        if record.get("fingerprint") != fp:
            raise SystemExit(f"{curve_file} was made with other settings (preset, --seeds, "
                             "--eval-seed, --data-seed or --points); drop --resume or choose "
                             "another --out")
    if record is None:
        shutil.rmtree(cdir, ignore_errors=True)
        record = {"name": cand.name, "why": cand.why, "preset": describe(preset),
                  "seeds": list(seeds), "eval_seed": eval_seed, "data_seed": data_seed,
                  "fingerprint": fp, "methods": {}}
    record["run"] = run_info()
    dataset = load_demos(data_dir, preset, data_seed)
    record["dataset"] = {"episodes": len(dataset.episode_ends),
                         "steps": int(dataset.obs.shape[0])}
    steps = curve_steps(preset.train.steps, n_points, preset.train.log_every)
    env = shared_env()
    key = jax.random.PRNGKey(eval_seed)
    stopped = False
    for method in methods:
        cfg = preset.policy_config(method)
        policy, epolicy = diffusion.make_policy(cfg), eval_policy(cfg, preset)
        mrec = record["methods"].setdefault(method, {"points": [], "train_s": 0.0,
                                                     "finished": False})
        mdir = cdir / method
        done = {p["step"] for p in mrec["points"]}
        eval_s = max([p["eval_s"] for p in mrec["points"]], default=eval_reserve_s)
        fresh = not mrec["points"] and not (resume and (mdir / "ckpt").exists())
        for stop in steps:
            if stop in done:
                continue
            if budget.remaining() < eval_s + 30.0:
                stopped = True
                break
            t0 = time.perf_counter()
            fr = fit(policy, preset.train, dataset, seeds=seeds, run_dir=mdir,
                     resume=not fresh, max_seconds=budget.remaining() - eval_s, stop_at=stop)
            fresh = False
            mrec["train_s"] += time.perf_counter() - t0
            if fr.step < stop or budget.remaining() < eval_s:
                stopped = True
                break
            print(f"[{cand.name}] {METHOD_NAMES[method]} step {stop}: evaluating on "
                  f"{preset.n_eval_envs} + {preset.n_protocol} starts x {len(seeds)} seeds ...",
                  flush=True)
            t0 = time.perf_counter()
            res = evaluate_method(env, epolicy, fr.trainer.eval_params(fr.states), preset,
                                  n_envs=preset.n_eval_envs, key=key)
            dt = time.perf_counter() - t0
            eval_s = max(eval_s if mrec["points"] else 0.0, dt)
            point = {"step": stop, "loss": _last_loss(mdir / "metrics.jsonl", stop),
                     "eval_s": dt, **{k: np.asarray(res[k]).tolist() for k in
                                      ("score", "success", "protocol_score", "protocol_success")}}
            mrec["points"].append(point)
            mrec["points"].sort(key=lambda p: p["step"])
            mrec["finished"] = stop == steps[-1]
            save_json(curve_file, record)
            print(f"[{cand.name}] {METHOD_NAMES[method]} step {stop}: score "
                  f"{np.mean(point['score']):.3f} success {np.mean(point['success']):.3f} "
                  f"(protocol {np.mean(point['protocol_score']):.3f}) [{dt:.0f} s]", flush=True)
        if stopped:
            break
    record["finished"] = all(record["methods"].get(m, {}).get("finished") for m in methods)
    save_json(curve_file, record)
    if record["methods"]:
        plot_curves({cand.name: record}, cdir / "curves.png")
    return record


def summary_rows(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per candidate and method: last point's score / success (mean ± std over
    seeds), the rise from the first point, whether every seed rose, train and eval time."""
    rows = []
    for rec in records:
        for method, m in rec["methods"].items():
            pts = m["points"]
            if not pts:
                continue
            first, last = np.asarray(pts[0]["score"]), np.asarray(pts[-1]["score"])
            succ = np.asarray(pts[-1]["success"])
            rows.append({
                "candidate": rec["name"], "method": METHOD_NAMES[method],
                "steps": f"{pts[-1]['step']}/{rec['preset']['steps']}",
                "score": f"{last.mean():.3f} ± {last.std(ddof=1) if last.size > 1 else 0:.3f}",
                "success": f"{succ.mean():.3f} ± {succ.std(ddof=1) if succ.size > 1 else 0:.3f}",
                "protocol score": f"{np.mean(pts[-1]['protocol_score']):.3f}",
                "rise": f"{(last - first).mean():+.3f}" if len(pts) > 1 else "",
                "rising": (("yes" if bool(np.all(last > first)) else "no")
                           if len(pts) > 1 else ""),
                "curve (score)": " ".join(f"{np.mean(p['score']):.2f}" for p in pts),
                "train s": m["train_s"], "eval s": float(np.mean([p["eval_s"] for p in pts])),
            })
    return rows


SUMMARY_COLUMNS = ("candidate", "method", "steps", "score", "success", "protocol score",
                   "rise", "rising", "curve (score)", "train s", "eval s")


def plot_curves(records: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """Score and success against steps, one line per candidate and method (mean over seeds)
    with a band from the lowest to the highest seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, rec in records.items():
        for method, m in rec["methods"].items():
            pts = m["points"]
            if not pts:
                continue
            x = [p["step"] for p in pts]
            label = METHOD_NAMES[method] if len(records) == 1 else f"{name} {METHOD_NAMES[method]}"
            style = "-" if method == "dp_t" else "--"
            for ax, k in zip(axes, ("score", "success"), strict=True):
                y = np.asarray([p[k] for p in pts])  # (points, seeds)
                (line,) = ax.plot(x, y.mean(axis=1), style, marker="o", label=label)
                ax.fill_between(x, y.min(axis=1), y.max(axis=1), alpha=0.15,
                                color=line.get_color())
    for ax, k in zip(axes, ("score (random starts)", "success (random starts)"), strict=True):
        ax.set_xlabel("training step")
        ax.set_ylabel(k)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_summary(out: Path) -> list[dict[str, Any]]:
    """`<out>/search.json`, `search.md` and `curves.png` from every `<out>/*/curve.json`."""
    records = {}
    for f in sorted(Path(out).glob("*/curve.json")):
        rec = json.loads(f.read_text())
        records[rec["name"]] = rec
    order = [n for n in GRID if n in records] + sorted(set(records) - set(GRID))
    records = {n: records[n] for n in order}
    rows = summary_rows(list(records.values()))
    save_json(Path(out) / "search.json", {"candidates": list(records.values()),
                                          "summary": rows})
    knobs = [{"candidate": n, **r["preset"]} for n, r in records.items()]
    knob_cols = ("candidate", *[k for k in (knobs[0] if knobs else {}) if k != "candidate"])
    (Path(out) / "search.md").write_text(
        "# Push-T quick-preset search: learning curves\n\n"
        + markdown_table(rows, SUMMARY_COLUMNS)
        + "\nscore / success: the last point, mean ± std over seeds, on the random starts; "
          "rise: last minus first point's score (mean over seeds); rising: every seed's last "
          "score above its first; curve: mean score at each point.\n\n## Candidates\n\n"
        + markdown_table(knobs, knob_cols))
    if records:
        plot_curves(records, Path(out) / "curves.png")
    return rows


def run_train(cands: Sequence[Candidate], args: argparse.Namespace) -> bool:
    """`--train` for `cands` within `--max-seconds`; True when all finished."""
    budget = Budget(args.max_seconds)
    finished = True
    for cand in cands:
        rec = train_candidate(cand, out=Path(args.out), data_dir=args.data_dir,
                              seeds=list(range(args.seeds)), n_points=args.points, budget=budget,
                              resume=args.resume, eval_seed=args.eval_seed,
                              data_seed=args.data_seed, eval_reserve_s=args.eval_reserve,
                              methods=args.methods)
        if not rec["finished"]:
            finished = False
            break
    rows = write_summary(Path(args.out))
    print(markdown_table(rows, SUMMARY_COLUMNS))
    if not finished:
        print(f"stopped by --max-seconds; continue with --resume --out {args.out}", flush=True)
    return finished


# ----------------------------------------------------------------------------- --end-to-end


def run_end_to_end(cand: Candidate, args: argparse.Namespace) -> dict[str, Any]:
    """Time `python -m experiments.pusht` on `cand`'s preset in a fresh process with fresh
    demos (registered in that process's `experiments.pusht.PRESETS`): the README command's
    wall time without the install."""
    run_dir = Path(args.out) / "end_to_end" / cand.name
    shutil.rmtree(run_dir, ignore_errors=True)
    code = ("import sys; from experiments import pusht; from experiments.bench import "
            "quick_search as q; c = q.GRID[sys.argv[1]]; pusht.PRESETS[c.name] = lambda: "
            "c.preset; pusht.main(sys.argv[2:])")
    with tempfile.TemporaryDirectory() as tmp:
        argv = [cand.name, "--preset", cand.name, "--seeds", str(args.seeds), "--out",
                str(run_dir), "--data", str(Path(tmp) / "demos.npz")]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code, *argv], cwd=REPO, check=True)
        wall = time.perf_counter() - t0
    per_seed = json.loads((run_dir / "results_per_seed.json").read_text())
    res = {"name": cand.name, "command_s": wall, "with_install_s": wall + args.install_seconds,
           "budget_s": args.budget_seconds, "per_seed": per_seed["per_seed"],
           "run": run_info()}
    save_json(Path(args.out) / "end_to_end" / f"{cand.name}.json", res)
    print(f"[{cand.name}] README command {wall:.0f} s (+ install {args.install_seconds:.0f} s "
          f"= {wall + args.install_seconds:.0f} s of {args.budget_seconds:.0f} s)", flush=True)
    return res


# ----------------------------------------------------------------------------- CLI


def _methods(s: str) -> list[str]:
    names = [x.strip() for x in s.split(",") if x.strip()]
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown methods {unknown}; choose from {METHODS}")
    return names


def parser() -> argparse.ArgumentParser:
    """CLI flags."""
    p = argparse.ArgumentParser(prog="python -m experiments.bench.quick_search",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--list", action="store_true", help="print the grid and exit")
    mode.add_argument("--cost", action="store_true",
                      help="measure each candidate's compile, step and eval times here (with "
                           "the quick preset alongside) and estimate the README command's "
                           "wall time")
    mode.add_argument("--train", action="store_true",
                      help="train both methods and record a learning curve per candidate")
    mode.add_argument("--end-to-end", action="store_true", dest="end_to_end",
                      help="time the README command (experiments.pusht) on each candidate, "
                           "fresh process and fresh demos")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME",
                   help=f"candidates to run (default: all): {', '.join(GRID)}")
    p.add_argument("--methods", type=_methods, default=list(METHODS),
                   help="comma-separated methods (default: dp_t,dp_wavelet)")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "quick_search",
                   help="output directory (default runs/quick_search)")
    p.add_argument("--data-dir", type=Path, default=REPO / "runs" / "pusht" / "demos",
                   dest="data_dir",
                   help="where the expert demos are kept and collected when missing (default "
                        "runs/pusht/demos, experiments.pusht's)")
    p.add_argument("--seeds", type=int, default=3, help="vmapped training seeds (default 3)")
    p.add_argument("--data-seed", type=int, default=0, dest="data_seed",
                   help="seed of the expert demos (default 0)")
    p.add_argument("--eval-seed", type=int, default=0, dest="eval_seed",
                   help="seed of the evaluation's random starts and sampling noise (default 0)")
    p.add_argument("--points", type=int, default=5,
                   help="--train: evaluations along each learning curve, evenly spaced, the "
                        "last at the final step (default 5)")
    p.add_argument("--max-seconds", type=float, default=None, dest="max_seconds",
                   help="--train: wall-clock budget of this invocation; stops with a "
                        "checkpoint and the points so far (continue with --resume)")
    p.add_argument("--resume", action="store_true",
                   help="--train: continue the curves in --out (without it, a candidate's "
                        "directory there starts afresh)")
    p.add_argument("--eval-reserve", type=float, default=120.0, dest="eval_reserve",
                   help="--train: seconds kept for an evaluation before its first one was "
                        "timed (default 120)")
    p.add_argument("--repeats", type=int, default=3,
                   help="--cost: interleaved timing rounds of one train chunk (default 3)")
    p.add_argument("--eval-repeats", type=int, default=1, dest="eval_repeats",
                   help="--cost: timed evaluations after the first (compiling) one, "
                        "interleaved (default 1)")
    p.add_argument("--collect-seconds", type=float, default=None, dest="collect_seconds",
                   help="--cost: use this collection time instead of timing one in a fresh "
                        "process")
    p.add_argument("--install-seconds", type=float, default=90.0, dest="install_seconds",
                   help="seconds the README's `pip install` takes, added to the estimate "
                        "(default 90: BENCHMARKS.md, \"CPU: quick presets and the test suite\")")
    p.add_argument("--budget-seconds", type=float, default=720.0, dest="budget_seconds",
                   help="the README command's budget, install included (default 720)")
    p.add_argument("--baseline-seconds", type=float, default=600.0, dest="baseline_seconds",
                   help="--cost: the README command's wall time with the quick preset, "
                        "install included, on the machine the budget is for; each "
                        "candidate's is this scaled by its cost ratio to quick (default 600: "
                        "about 10 minutes on the 2-core CPU; BENCHMARKS.md, \"CPU: quick "
                        "presets and the test suite\")")
    p.add_argument("--compile-cache", type=Path, default=None, dest="compile_cache",
                   help="JAX persistent compilation cache (default <out>/xla_cache): a resumed "
                        "fit() reuses its compiled train chunk from it instead of compiling "
                        "again; 'none' turns it off")
    return p


def _enable_compile_cache(args: argparse.Namespace) -> None:
    path = args.compile_cache if args.compile_cache is not None else Path(args.out) / "xla_cache"
    if str(path).lower() == "none":
        return
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv: list[str] | None = None) -> None:
    """Entry point of `python -m experiments.bench.quick_search`."""
    args = parser().parse_args(argv)
    for flag in ("seeds", "points", "repeats"):
        if getattr(args, flag) < 1:
            raise SystemExit(f"--{flag} must be >= 1, got {getattr(args, flag)}")
    if args.eval_repeats < 0:
        raise SystemExit(f"--eval-repeats must be >= 0, got {args.eval_repeats}")
    cands = select(args.only)
    if args.list:
        for c in cands:
            print(f"{c.name:14s} {c.why}\n{'':14s} {describe(c.preset)}")
        return
    if args.cost:
        run_cost(cands, args)
    elif args.end_to_end:
        for c in cands:
            run_end_to_end(c, args)
    else:
        _enable_compile_cache(args)
        run_train(cands, args)


if __name__ == "__main__":
    main(sys.argv[1:])
