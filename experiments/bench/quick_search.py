"""Search for a Push-T quick preset that learns within the README's CPU budget.

    python -m experiments.bench.quick_search --list                      # the grid
    python -m experiments.bench.quick_search --cost                      # every candidate's cost
    python -m experiments.bench.quick_search --cost --only w64-lv1 quick
    python -m experiments.bench.quick_search --train --only h16-w64-L4-4k --out runs/qs
    python -m experiments.bench.quick_search --train --max-seconds 400 --resume --out DIR
    python -m experiments.bench.quick_search --end-to-end --only w64-lv1

Each candidate is an `experiments.pusht.PushTPreset` (trunks, horizon, demos, steps, batch,
learning-rate schedule, evaluation envs) for both methods, DP-T and DP-Wavelet, trained for
the same steps on the same demos; `quick` is `experiments.pusht.quick()` itself, the baseline;
`tiny` is a seconds-scale smoke candidate (for checking a command's flags), left out unless
`--only` names it. The grid holds cheap candidates of the quick trunks' horizon 8 beside
candidates of Diffusion Policy's horizon 16 (8 action steps), 64 to 256 wide, 4 to 8 layers,
4000 to 6000 steps: the first answer what fits the CPU budget, the second whether anything
of a size near it learns Push-T at all (`--train` on a GPU answers that quickly).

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

`--train` trains each method with one `wpjax.train.fit` call per candidate (one compiled
train program) whose `evaluate_fn` rolls the EMA params out every steps / `--points` steps
and at the last step, in one compiled rollout program per candidate and method (the numbers
of `experiments.pusht.evaluate_method` with the same key: `--n-envs` random starts from
`--eval-seed`, then the protocol's starts): a learning curve, per seed. All candidates' DP-T
run before any DP-Wavelet, so a stop by `--max-seconds` leaves DP-T's curves of every
candidate. It writes `<out>/<name>/curve.json` after every method, `<out>/<name>/curves.png`,
and for every candidate found in `--out` `<out>/search.json`, `<out>/search.md` and
`<out>/curves.png`; the training runs (checkpoints: large) live in `--train-dir`, so `--out`
holds only small files. `--max-seconds` stops before the budget (a checkpoint, the points so
far); `--resume` goes on from there.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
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
from experiments import cli, pusht, rundir
from experiments.bench.harness import compile_train_chunks, timed
from experiments.protocol import Precompiled, enable_compilation_cache
from experiments.pusht import METHOD_NAMES, PushTPreset
from wpjax import data as wdata
from wpjax.algos import diffusion
from wpjax.nn import DPWaveletConfig, TDiffConfig
from wpjax.sampling import SamplingOptions
from wpjax.train import TrainConfig, fit, make_train
from wpjax.trees import param_count

REPO = Path(__file__).resolve().parents[2]
METHODS = tuple(METHOD_NAMES)  # ("dp_t", "dp_wavelet")
LOG_EVERY = 100  # steps per compiled train chunk (as experiments.pusht.quick)
CURVE_KEYS = ("score", "success", "protocol_score", "protocol_success")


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
    sampling: SamplingOptions | None = None,
) -> PushTPreset:
    """A quick-style preset: DP-T and DP-Wavelet of one size (`n_emb` wide, `n_layer` layers;
    DP-Wavelet has `n_levels` lifting levels, by default the official floor(n_layer / 2) + 1;
    each level runs two decoder layers, its splitter and its fuser), 2 observation steps,
    AdamW with linear warmup then cosine decay to 0, DP's EMA; evaluation with `sampling`
    (None: DDIM-10) on `n_eval_envs` random + `n_protocol` protocol starts per seed;
    `log_every` steps per compiled chunk; demos collected in batches of `expert_batch` (the
    demos depend on it, and their file name does not: every candidate uses quick's 8)."""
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
                       n_eval_envs=n_eval_envs, n_protocol=n_protocol,
                       eval_sampling=sampling or SamplingOptions(sampler="ddim",
                                                                 denoising_steps=10),
                       expert_batch=expert_batch, n_record=2)


SMOKE = "tiny"  # the smoke candidate: in GRID, outside the default selection


def _grid() -> dict[str, Candidate]:
    # The cost of a candidate on the 2-core CPU is, in order: its evaluations, DP-Wavelet's
    # train steps, the compiles, the demo collection (each batch of 8 demos), DP-T's steps.
    # Horizon 16 makes DP-Wavelet's CPU step several times slower than at 8 (`--cost`), so
    # the cheap candidates keep horizon 8 with 4 action steps, 32 random + 50 protocol
    # starts and one lifting level. The horizon-16 ones are DP's Push-T setting at sizes
    # between the quick trunks (32 wide, 2 layers: they do not learn Push-T) and the paper's
    # (256 wide, 8 layers: score 0.86 at 15k steps with 200 demos); all use 50 demos, so one
    # collection serves them.
    cheap = dict(n_layer=2, n_head=4, horizon=8, n_action_steps=4, batch_size=64, lr=1e-3,
                 warmup=100, n_eval_envs=32)
    dp = dict(n_demos=50, horizon=16, n_action_steps=8, n_head=4, n_eval_envs=32)
    cands = [
        Candidate(pusht.quick(), "the README's preset today (baseline)"),
        Candidate(candidate("w64-lv1", n_demos=50, n_emb=64, n_levels=1, steps=1500, **cheap),
                  "twice quick's width, one lifting level (DP-Wavelet runs 2 decoder layers, "
                  "as DP-T), 50 demos, 1500 steps"),
        Candidate(candidate("w96-lv1", n_demos=50, n_emb=96, n_levels=1, steps=1000, **cheap),
                  "width over steps: 96 wide, 1000 steps"),
        Candidate(candidate("h8-w128-L4-4k", n_demos=50, n_emb=128, n_layer=4, n_head=4,
                            horizon=8, n_action_steps=4, steps=4000, batch_size=128, lr=5e-4,
                            warmup=300, n_eval_envs=32),
                  "h16-w128-L4-4k at quick's horizon 8 (4 action steps): is DP's horizon "
                  "needed? (DP-Wavelet's CPU step is much cheaper at 8)"),
        Candidate(candidate("h16-w64-L4-4k", n_emb=64, n_layer=4, steps=4000, batch_size=128,
                            lr=1e-3, warmup=200, **dp),
                  "DP's horizon, 64 wide, 4 layers (DP-Wavelet 3 levels), 4000 steps: the "
                  "cheapest of DP's setting"),
        Candidate(candidate("h16-w128-L4-4k", n_emb=128, n_layer=4, steps=4000, batch_size=128,
                            lr=5e-4, warmup=300, **dp),
                  "DP's horizon, 128 wide, 4 layers, 4000 steps: does a mid-size DP-T learn "
                  "Push-T from 50 demos?"),
        Candidate(candidate("h16-w256-L8-6k", n_emb=256, n_layer=8, steps=6000, batch_size=256,
                            lr=3e-4, warmup=500, **dp),
                  "the paper's trunks (256 wide, 8 layers, DP-Wavelet 5 levels) for 6000 "
                  "steps on 50 demos: what the size buys (far over the CPU budget)"),
        Candidate(candidate(SMOKE, n_demos=2, n_emb=8, n_layer=1, n_head=1, horizon=8,
                            n_action_steps=4, steps=4, batch_size=8, lr=1e-3, warmup=1,
                            n_eval_envs=3, n_protocol=2, log_every=2,
                            sampling=SamplingOptions(sampler="ddim", denoising_steps=2)),
                  "seconds-scale smoke candidate (checks a command's flags; not a preset "
                  "candidate)"),
    ]
    return {c.name: c for c in cands}


GRID: dict[str, Candidate] = _grid()


def select(names: Sequence[str] | None, grid: Mapping[str, Candidate] = GRID) -> list[Candidate]:
    """The candidates named by `--only`, in `grid` order; all but the smoke one when None or
    empty."""
    if not names:
        return [c for n, c in grid.items() if n != SMOKE]
    unknown = [n for n in names if n not in grid]
    if unknown:
        raise cli.UsageError(f"--only: unknown candidates {unknown}; choose from {list(grid)}")
    return [grid[n] for n in grid if n in names]


def curve_every(steps: int, n_points: int, log_every: int) -> int:
    """Steps between two points of a curve: the smallest multiple of `log_every` (the chunk
    `fit` runs, so no stop costs another compile) that gives at most `n_points` points."""
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    chunks = steps // log_every
    if steps % log_every or chunks < n_points:
        raise ValueError(f"steps={steps} must be a multiple of log_every={log_every} with at "
                         f"least n_points={n_points} chunks; pass fewer --points")
    return log_every * math.ceil(chunks / n_points)


def curve_steps(steps: int, n_points: int, log_every: int) -> list[int]:
    """The steps `fit` evaluates at with `evaluate_every=curve_every(...)`: every multiple of
    it below `steps`, then `steps`."""
    every = curve_every(steps, n_points, log_every)
    return [*range(every, steps, every), steps]


def describe(preset: PushTPreset) -> dict[str, Any]:
    """The knobs of `preset` that the search varies, as one flat dict (tables, JSON)."""
    cfg = preset.policy_config("dp_t")
    t = preset.train
    return {"n_demos": preset.n_demos, "n_emb": cfg.trunk.n_emb, "n_layer": cfg.trunk.n_layer,
            "n_head": cfg.trunk.n_head,
            "wavelet_levels": preset.policy_config("dp_wavelet").trunk.levels,
            "horizon": cfg.horizon,
            "n_action_steps": cfg.n_action_steps, "steps": t.steps, "log_every": t.log_every,
            "batch_size": t.batch_size,
            "lr": t.lr, "warmup": t.warmup, "cosine": t.cosine, "weight_decay": t.weight_decay,
            "ema": t.ema, "n_eval_envs": preset.n_eval_envs, "n_protocol": preset.n_protocol,
            "sampler": preset.eval_sampling.label(), "expert_batch": preset.expert_batch}


# ----------------------------------------------------------------------------- demos, evaluation


def demo_path(n_demos: int, data_seed: int, data_dir: Path | None = None) -> Path:
    """The demo file of `n_demos` expert demos of `data_seed`: `experiments.pusht`'s
    (`default_data_path`), or the same file name under `data_dir`."""
    path = pusht.default_data_path(n_demos, data_seed)
    return path if data_dir is None else Path(data_dir) / path.name


def load_demos(preset: PushTPreset, data_seed: int, data_dir: Path | None = None
               ) -> wdata.EpisodeDataset:
    """The preset's demos (collected with its expert batch when missing)."""
    return pusht.load_or_collect(demo_path(preset.n_demos, data_seed, data_dir), preset.n_demos,
                                 seed=data_seed, batch=preset.expert_batch)


@functools.cache
def shared_env() -> P.PushT:
    """The Push-T env of this process's evaluations (one, so its programs compile once)."""
    return P.PushT()


@dataclasses.dataclass(frozen=True, eq=False)
class CurveEval:
    """One candidate's and method's evaluation, one compiled rollout program for every call:
    `__call__(params)` (seed-stacked eval params) -> {'score', 'success', 'protocol_score',
    'protocol_success': (n_seeds,)}, the numbers of `experiments.pusht.evaluate_method`
    with `n_envs` and `key`."""

    program: pusht.RolloutProgram
    n_envs: int
    policy_key: jax.Array

    def __call__(self, params: Any) -> dict[str, np.ndarray]:
        m = pusht.metrics_of(self.program(params, self.policy_key), self.n_envs)
        return {k: m[k] for k in CURVE_KEYS}

    def precompile(self, params_like: Any) -> Precompiled:
        """Compile the program in a background thread for params shaped as `params_like`."""
        return self.program.precompile(params_like, self.policy_key)


@functools.cache
def curve_eval(preset: PushTPreset, method: str, *, n_envs: int, n_seeds: int,
               eval_seed: int = 0, env: P.PushT | None = None) -> CurveEval:
    """`CurveEval` of `method` sampling as the preset evaluates (`pusht.eval_config`), on
    `n_envs` random starts from `split(PRNGKey(eval_seed))[0]` and the preset's protocol
    starts, the policy's noise from its `[1]` (as `evaluate_method` with that key), in `env`
    (default `shared_env()`). One per distinct argument set in a process (cached), so a
    resumed method in the same process reuses the compiled program."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    k_starts, k_policy = jax.random.split(jax.random.PRNGKey(eval_seed))
    policy = diffusion.make_policy(pusht.eval_config(preset.policy_config(method), preset))
    starts = pusht.eval_starts(n_envs, preset.n_protocol, key=k_starts)
    prog = pusht.rollout_program(env if env is not None else shared_env(), policy, starts,
                                 n_seeds=n_seeds)
    return CurveEval(program=prog, n_envs=n_envs, policy_key=k_policy)


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A Markdown table of `rows` (dicts) in `columns`; floats with 3 significant decimals."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            if not math.isfinite(v):
                return ""
            return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.3f}".rstrip("0")
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- --cost


def collect_seconds(n_demos: int, expert_batch: int, data_seed: int,
                    data_dir: Path | None = None) -> float:
    """Wall time of a fresh Python process that imports experiments.pusht and collects
    `n_demos` expert demos (what the README command spends before training). The demos land
    at `demo_path` when it lacks them, so training reuses them."""
    target = demo_path(n_demos, data_seed, data_dir)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / target.name
        code = ("import sys; from pathlib import Path; from experiments.pusht import "
                "load_or_collect; load_or_collect(Path(sys.argv[1]), int(sys.argv[2]), "
                "seed=int(sys.argv[3]), batch=int(sys.argv[4]), progress=False)")
        _, seconds = timed(lambda: subprocess.run(
            [sys.executable, "-c", code, str(path), str(n_demos), str(data_seed),
             str(expert_batch)], cwd=REPO, check=True), wait=lambda _: None)
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(path, target)
    return seconds


def measure_cost(
    cands: Sequence[Candidate], datasets: Mapping[str, wdata.EpisodeDataset], *, seeds: int,
    repeats: int, eval_repeats: int, eval_seed: int = 0, methods: Sequence[str] = METHODS,
    n_envs: int | None = None, log: Callable[[str], None] = lambda s: None,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Per candidate and method: params, init_s, compile_s, val_s (first validation loss:
    compile + run), eval_first_s (compile + run), chunk_s and eval_s (medians of `repeats`
    and `eval_repeats` rounds, each round timing every candidate and method in turn, so that
    a change of the machine's load shifts them all alike), step_ms, eval_compile_s, fit_s.

    Everything is compiled first, then timed round by round (`harness.timed`). Each
    candidate gets its own env (its first evaluation compiles the reset program, as the
    README command's first method does) and evaluates on its `n_eval_envs` random starts
    (`n_envs` when given) + its protocol starts. The train states are the seeds' fresh ones:
    a step's time does not depend on the values."""
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in range(seeds)])
    live: dict[tuple[str, str], dict[str, Any]] = {}
    rows: dict[str, dict[str, dict[str, Any]]] = {c.name: {} for c in cands}
    for cand in cands:
        preset, env = cand.preset, P.PushT()
        for method in methods:
            log(f"[{cand.name}] {METHOD_NAMES[method]}: compiling the train chunk ...")
            trainer = make_train(diffusion.make_policy(preset.policy_config(method)),
                                 preset.train, datasets[cand.name])
            states, init_s = timed(lambda t=trainer: t.init_states(keys))
            (run, _), compile_s = timed(
                lambda t=trainer, s=states, n=preset.train.log_every: compile_train_chunks(t, s, n),
                wait=lambda _: None)
            (states, _), _ = timed(lambda r=run, s=states: r(s))  # first run: allocations
            _, val_s = timed(lambda t=trainer, s=states: t.val_losses(s))
            evaluate = curve_eval(preset, method, n_envs=n_envs or preset.n_eval_envs,
                                  n_seeds=seeds, eval_seed=eval_seed, env=env)
            lv = {"run": run, "states": states, "trainer": trainer, "evaluate": evaluate}
            log(f"[{cand.name}] {METHOD_NAMES[method]}: compiling the evaluation ...")
            eval_first_s = _eval_once(lv)
            live[cand.name, method] = lv
            rows[cand.name][method] = {
                "params": param_count(jax.tree.map(lambda x: x[0], states.params["net"])),
                "init_s": init_s, "compile_s": compile_s, "val_s": val_s,
                "eval_first_s": eval_first_s, "chunk_s_all": [], "eval_s_all": []}
    for rnd in range(repeats):
        log(f"timing round {rnd + 1}/{repeats} of the train chunks ...")
        for (name, method), lv in live.items():
            (lv["states"], _), dt = timed(lambda lv=lv: lv["run"](lv["states"]))
            rows[name][method]["chunk_s_all"].append(dt)
    for rnd in range(eval_repeats):
        log(f"timing round {rnd + 1}/{eval_repeats} of the evaluations ...")
        for (name, method), lv in live.items():
            rows[name][method]["eval_s_all"].append(_eval_once(lv))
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


def _eval_once(lv: Mapping[str, Any]) -> float:
    """Seconds of one evaluation of a live (compiled) candidate and method."""
    params = lv["trainer"].eval_params(lv["states"])
    return timed(lambda: lv["evaluate"](params), wait=lambda _: None)[1]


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
        datasets[cand.name] = load_demos(preset, args.data_seed, args.data_dir)
    rows = measure_cost(cands, datasets, seeds=args.seeds, repeats=args.repeats,
                        eval_repeats=args.eval_repeats, eval_seed=args.eval_seed,
                        methods=args.methods, n_envs=args.n_envs,
                        log=lambda s: print(s, flush=True))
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
    report = {"seeds": args.seeds, "n_envs": args.n_envs, "repeats": args.repeats,
              "eval_repeats": args.eval_repeats,
              "baseline": BASELINE, "baseline_s": args.baseline_seconds,
              "install_s": args.install_seconds, "budget_s": args.budget_seconds,
              "results": results, "run": rundir.run_info()}
    rundir.save_json(out / "cost.json", report)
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
    for rec in rundir.read_jsonl(metrics_path):
        if rec.get("step", math.inf) <= step:
            loss = rec.get("loss")
    return loss


def fingerprint(preset: PushTPreset, seeds: Sequence[int], *, eval_seed: int, data_seed: int,
                n_envs: int, n_points: int) -> str:
    """What a curve depends on; `--resume` refuses a curve file made with another."""
    return repr((preset, list(seeds), eval_seed, data_seed, n_envs, n_points))


def open_record(
    cand: Candidate, *, out: Path, train_dir: Path, seeds: Sequence[int], n_points: int,
    n_envs: int | None, resume: bool, eval_seed: int = 0, data_seed: int = 0,
) -> dict[str, Any]:
    """The curve record of `cand` (`<out>/<name>/curve.json`): the one there with `resume`
    when its settings match (else a `cli.UsageError`), else a fresh one, the candidate's old
    files in `out` and `train_dir` removed first. `n_envs`: random starts per seed at each
    point (None: the preset's `n_eval_envs`)."""
    preset = cand.preset
    n_envs = preset.n_eval_envs if n_envs is None else n_envs
    curve_every(preset.train.steps, n_points, preset.train.log_every)  # a bad --points: now
    cdir = Path(out) / cand.name
    curve_file = cdir / "curve.json"
    fp = fingerprint(preset, seeds, eval_seed=eval_seed, data_seed=data_seed, n_envs=n_envs,
                     n_points=n_points)
    if resume and curve_file.exists():
        record = rundir.load_json(curve_file)
        if record.get("fingerprint") != fp:
            raise cli.UsageError(
                f"--resume: {curve_file} was made with other settings (preset, --seeds, "
                "--eval-seed, --data-seed, --n-envs or --points); drop --resume or choose "
                "another --out")
        return record
    shutil.rmtree(cdir, ignore_errors=True)
    shutil.rmtree(Path(train_dir) / cand.name, ignore_errors=True)
    record = {"name": cand.name, "why": cand.why, "preset": describe(preset),
              "seeds": list(seeds), "eval_seed": eval_seed, "data_seed": data_seed,
              "n_envs": n_envs, "n_points": n_points, "fingerprint": fp, "methods": {}}
    rundir.save_json(curve_file, record)
    return record


def params_like(policy: Any, train: TrainConfig, dataset: wdata.EpisodeDataset,
                n_seeds: int) -> Any:
    """ShapeDtypeStructs of the seed-stacked eval params `fit` will train (no compute)."""
    trainer = make_train(policy, train, dataset)
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in range(n_seeds)])
    return jax.eval_shape(lambda: trainer.eval_params(trainer.init_states(keys)))


def train_method(
    cand: Candidate, method: str, record: dict[str, Any], *, out: Path, train_dir: Path,
    dataset: wdata.EpisodeDataset, budget: Budget, eval_reserve_s: float = 60.0,
    precompile: bool = False, stop_at: int | None = None,
    log: Callable[[str], None] = print,
) -> bool:
    """Train `method` of `cand` with one `fit` call (in `<train_dir>/<name>/<method>`,
    resumed when it holds a run) and its learning curve as `fit`'s `evaluate_fn`; updates
    `record` and `<out>/<name>/curve.json`. True when the method reached its last step.

    The method is not started when less than an evaluation's time (its measured one, else
    `eval_reserve_s`) + 30 s is left; `fit` keeps the same margin before every chunk.
    `precompile`: compile the rollout program in a background thread while the first train
    chunk compiles (for GPUs, whose host is otherwise idle). `stop_at`: stop (checkpointed)
    at that step, as `fit` does; a later call goes on."""
    preset, seeds = cand.preset, list(record["seeds"])
    mrec = record["methods"].setdefault(method, {"points": [], "finished": False, "step": 0,
                                                 "wall_s": 0.0, "calls": []})
    if mrec["finished"]:
        return True
    reserve = max([p["eval_s"] for p in mrec["points"]], default=eval_reserve_s)
    if budget.remaining() < reserve + 30.0:
        return False
    every = curve_every(preset.train.steps, record["n_points"], preset.train.log_every)
    evaluate = curve_eval(preset, method, n_envs=record["n_envs"], n_seeds=len(seeds),
                          eval_seed=record["eval_seed"])
    policy = diffusion.make_policy(preset.policy_config(method))
    t0 = time.monotonic()
    pending = evaluate.precompile(params_like(policy, preset.train, dataset, len(seeds))
                                  ) if precompile else None
    label = f"[{cand.name}] {METHOD_NAMES[method]}"
    curve_file = Path(out) / cand.name / "curve.json"

    def point(step: int, params: Any) -> dict[str, np.ndarray]:
        nonlocal pending
        if pending is not None:
            pending.wait()
            pending = None
        log(f"{label} step {step}: evaluating on {record['n_envs']} + {preset.n_protocol} "
            f"starts x {len(seeds)} seeds ...")
        res, dt = timed(lambda: evaluate(params), wait=lambda _: None)
        log(f"{label} step {step}: score {res['score'].mean():.3f} success "
            f"{res['success'].mean():.3f} (protocol {res['protocol_score'].mean():.3f})")
        # provisional until fit returns (its curve rows replace it): a process killed
        # mid-method still leaves the points so far in curve.json
        mrec["points"] = [q for q in mrec["points"] if q["step"] < step] + [
            {"step": step, "loss": None, "eval_s": dt, **{k: res[k] for k in CURVE_KEYS}}]
        rundir.save_json(curve_file, record)
        return res

    mdir = Path(train_dir) / cand.name / method
    step0 = mrec["step"]
    fr = fit(policy, preset.train, dataset, seeds=seeds, run_dir=mdir, resume=True,
             max_seconds=budget.remaining(), safety_seconds=30.0 + reserve,
             stop_at=stop_at, evaluate_every=every, evaluate_fn=point, tensorboard=False)
    wall = time.monotonic() - t0
    new = [c for c in fr.curves if c["step"] > step0]
    mrec["points"] = [{"step": int(c["step"]),
                       "loss": _last_loss(mdir / "metrics.jsonl", int(c["step"])),
                       "eval_s": float(c["eval_seconds"]), **{k: c[k] for k in CURVE_KEYS}}
                      for c in fr.curves]
    mrec["params"] = param_count(jax.tree.map(lambda x: x[0], fr.states.params["net"]))
    mrec["step"], mrec["finished"] = int(fr.step), bool(fr.finished)
    mrec["step_ms"] = step_ms(mdir / "metrics.jsonl", preset.train.log_every)
    mrec["wall_s"] += wall
    mrec["calls"].append({"wall_s": wall, "steps": int(fr.step) - step0,
                          "first_chunk_s": fr.first_chunk_seconds,
                          "eval_s": [float(c["eval_seconds"]) for c in new],
                          "precompiled": precompile})
    record["run"] = rundir.run_info()
    record["dataset"] = {"episodes": len(dataset.episode_ends),
                         "steps": int(dataset.obs.shape[0])}
    record["finished"] = all(record["methods"].get(m, {}).get("finished") for m in METHODS)
    rundir.save_json(curve_file, record)
    plot_curves({cand.name: record}, Path(out) / cand.name / "curves.png")
    if not fr.finished and stop_at is None:
        log(f"{label}: stopped at step {fr.step} of {preset.train.steps} by --max-seconds")
    return bool(fr.finished)


def step_ms(metrics_path: Path, log_every: int) -> float:
    """Train milliseconds per step from `fit`'s `metrics.jsonl`: the median gap between the
    time stamps of consecutive rows `log_every` steps apart, over `log_every` (the gaps
    that also hold an evaluation, a checkpoint or a compile are the few, so the median
    leaves them out); NaN with no such gap."""
    rows = rundir.read_jsonl(metrics_path) if Path(metrics_path).exists() else []
    gaps = [b["time"] - a["time"] for a, b in zip(rows, rows[1:], strict=False)
            if b["step"] - a["step"] == log_every]
    return 1e3 * float(np.median(gaps)) / log_every if gaps else math.nan


def summary_rows(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per candidate and method: last point's score / success (mean ± std over
    seeds), the rise from the first point, whether every seed rose, the method's wall time
    (training, compiles and curve included), its train ms per step, the median evaluation."""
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
                "wall s": float(m.get("wall_s", math.nan)),
                "step ms": m.get("step_ms", math.nan),
                "eval s": float(np.median([p["eval_s"] for p in pts])),
            })
    return rows


SUMMARY_COLUMNS = ("candidate", "method", "steps", "score", "success", "protocol score",
                   "rise", "rising", "curve (score)", "wall s", "step ms", "eval s")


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
        rec = rundir.load_json(f)
        records[rec["name"]] = rec
    order = [n for n in GRID if n in records] + sorted(set(records) - set(GRID))
    records = {n: records[n] for n in order}
    rows = summary_rows(list(records.values()))
    rundir.save_json(Path(out) / "search.json", {"candidates": list(records.values()),
                                                 "summary": rows})
    knobs = [{"candidate": n, **r["preset"], "n_envs (curve)": r["n_envs"]}
             for n, r in records.items()]
    knob_cols = ("candidate", *[k for k in (knobs[0] if knobs else {}) if k != "candidate"])
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "search.md").write_text(
        "# Push-T quick-preset search: learning curves\n\n"
        + markdown_table(rows, SUMMARY_COLUMNS)
        + "\nscore / success: the last point, mean ± std over seeds, on the random starts; "
          "rise: last minus first point's score (mean over seeds); rising: every seed's last "
          "score above its first; curve: mean score at each point; wall s: the method's "
          "`fit` calls (compiles, training and curve); step ms: train time per step of "
          "the vmapped seeds (median over chunks); eval s: median seconds of a curve point "
          "(the first includes the rollout's compile unless it was precompiled).\n\n"
          "## Candidates\n\n" + markdown_table(knobs, knob_cols))
    if records:
        plot_curves(records, Path(out) / "curves.png")
    return rows


def run_train(cands: Sequence[Candidate], args: argparse.Namespace) -> bool:
    """`--train` for `cands` within `--max-seconds`, every candidate's first method before
    any candidate's second; True when all finished."""
    budget = Budget(args.max_seconds)
    out, train_dir = Path(args.out), Path(args.train_dir)
    precompile = (jax.default_backend() != "cpu") if args.precompile is None else args.precompile
    seeds = list(range(args.seeds))
    records = {c.name: open_record(c, out=out, train_dir=train_dir, seeds=seeds,
                                   n_points=args.points, n_envs=args.n_envs,
                                   resume=args.resume, eval_seed=args.eval_seed,
                                   data_seed=args.data_seed) for c in cands}
    datasets: dict[tuple[int, int], wdata.EpisodeDataset] = {}
    finished = True
    for method in args.methods:
        for cand in cands:
            p = cand.preset
            if (p.n_demos, p.expert_batch) not in datasets:
                datasets[p.n_demos, p.expert_batch] = load_demos(p, args.data_seed,
                                                                 args.data_dir)
            finished = train_method(
                cand, method, records[cand.name], out=out, train_dir=train_dir,
                dataset=datasets[p.n_demos, p.expert_batch], budget=budget,
                eval_reserve_s=args.eval_reserve, precompile=precompile,
                log=lambda s: print(s, flush=True))
            write_summary(out)
            if not finished:
                break
        if not finished:
            break
    rows = write_summary(out)
    print(markdown_table(rows, SUMMARY_COLUMNS), flush=True)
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
        _, wall = timed(lambda: subprocess.run([sys.executable, "-c", code, *argv], cwd=REPO,
                                               check=True), wait=lambda _: None)
    per_seed = json.loads((run_dir / "results_per_seed.json").read_text())
    res = {"name": cand.name, "command_s": wall, "with_install_s": wall + args.install_seconds,
           "budget_s": args.budget_seconds, "per_seed": per_seed["per_seed"],
           "run": rundir.run_info()}
    rundir.save_json(Path(args.out) / "end_to_end" / f"{cand.name}.json", res)
    print(f"[{cand.name}] README command {wall:.0f} s (+ install {args.install_seconds:.0f} s "
          f"= {wall + args.install_seconds:.0f} s of {args.budget_seconds:.0f} s)", flush=True)
    return res


# ----------------------------------------------------------------------------- CLI


def parser() -> argparse.ArgumentParser:
    """CLI flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.quick_search",
                           description=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter,
                           epilog=cli.EPILOG)
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--list", action="store_true", help="print the grid and exit")
    mode.add_argument("--cost", action="store_true",
                      help="measure each candidate's compile, step and eval times here (with "
                           "the quick preset alongside) and estimate the README command's "
                           "wall time")
    mode.add_argument("--train", action="store_true",
                      help="train the methods and record a learning curve per candidate")
    mode.add_argument("--end-to-end", action="store_true", dest="end_to_end",
                      help="time the README command (experiments.pusht) on each candidate, "
                           "fresh process and fresh demos")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME",
                   help=f"candidates to run (default: all but {SMOKE}): {', '.join(GRID)}")
    p.add_argument("--methods", type=cli.csv_list(METHODS), default=list(METHODS),
                   help="comma-separated methods, in the order they run (default: "
                        "dp_t,dp_wavelet)")
    p.add_argument("--out", type=Path, default=rundir.RUNS / "quick_search",
                   help="output directory of the small files: tables, JSON, PNGs (default "
                        "runs/quick_search)")
    p.add_argument("--train-dir", type=Path, default=rundir.RUNS / "quick_search_train",
                   dest="train_dir",
                   help="--train: where fit's run directories go, <train-dir>/<candidate>/"
                        "<method> (checkpoints, metrics.jsonl; large); a fresh run of a "
                        "candidate removes its old one (default runs/quick_search_train)")
    p.add_argument("--data-dir", type=Path, default=None, dest="data_dir",
                   help="folder of the expert demo files (collected there when missing; "
                        "default: experiments.pusht's, runs/pusht/demos)")
    p.add_argument("--seeds", type=cli.positive_int, default=3,
                   help="vmapped training seeds (default 3)")
    p.add_argument("--data-seed", type=cli.nonneg_int, default=0, dest="data_seed",
                   help="seed of the expert demos (default 0)")
    p.add_argument("--eval-seed", type=cli.nonneg_int, default=0, dest="eval_seed",
                   help="seed of the evaluation's random starts and sampling noise (default 0)")
    p.add_argument("--n-envs", type=cli.positive_int, default=None, dest="n_envs",
                   help="--train, --cost: random starts per seed of each evaluation, beside "
                        "the protocol's (default: each candidate's n_eval_envs)")
    p.add_argument("--points", type=cli.positive_int, default=5,
                   help="--train: evaluations along each learning curve, evenly spaced at "
                        "multiples of the train chunk, the last at the final step (default 5)")
    p.add_argument("--max-seconds", type=cli.nonneg_float, default=None, dest="max_seconds",
                   help="--train: wall-clock budget of this invocation; stops with a "
                        "checkpoint and the points so far (continue with --resume)")
    p.add_argument("--resume", action="store_true",
                   help="--train: continue the curves in --out (without it, a candidate's "
                        "files in --out and --train-dir start afresh)")
    p.add_argument("--eval-reserve", type=cli.nonneg_float, default=60.0, dest="eval_reserve",
                   help="--train: seconds kept for an evaluation before one was timed "
                        "(default 60)")
    p.add_argument("--precompile", action=argparse.BooleanOptionalAction, default=None,
                   help="--train: compile each rollout program in a background thread while "
                        "the method's first train chunk compiles (default: on unless JAX "
                        "runs on the CPU, whose cores the two compiles would share)")
    p.add_argument("--repeats", type=cli.positive_int, default=3,
                   help="--cost: interleaved timing rounds of one train chunk (default 3)")
    p.add_argument("--eval-repeats", type=cli.nonneg_int, default=1, dest="eval_repeats",
                   help="--cost: timed evaluations after the first (compiling) one, "
                        "interleaved (default 1)")
    p.add_argument("--collect-seconds", type=cli.nonneg_float, default=None,
                   dest="collect_seconds",
                   help="--cost: use this collection time instead of timing one in a fresh "
                        "process")
    p.add_argument("--install-seconds", type=cli.nonneg_float, default=90.0,
                   dest="install_seconds",
                   help="seconds the README's `pip install` takes, added to the estimate "
                        "(default 90: BENCHMARKS.md, \"CPU: quick presets and the test suite\")")
    p.add_argument("--budget-seconds", type=cli.positive_float, default=720.0,
                   dest="budget_seconds",
                   help="the README command's budget, install included (default 720)")
    p.add_argument("--baseline-seconds", type=cli.positive_float, default=600.0,
                   dest="baseline_seconds",
                   help="--cost: the README command's wall time with the quick preset, "
                        "install included, on the machine the budget is for; each "
                        "candidate's is this scaled by its cost ratio to quick (default 600: "
                        "about 10 minutes on the 2-core CPU; BENCHMARKS.md, \"CPU: quick "
                        "presets and the test suite\")")
    p.add_argument("--compile-cache", type=Path, default=rundir.RUNS / "jaxcache",
                   dest="compile_cache",
                   help="--train: JAX's persistent compilation cache (default runs/jaxcache, "
                        "experiments.pusht's; JAX_COMPILATION_CACHE_DIR wins): a resumed "
                        "candidate loads its programs instead of compiling them; 'none' "
                        "turns it off")
    return p


def main(argv: list[str] | None = None) -> None:
    """Entry point of `python -m experiments.bench.quick_search`: a user error (bad flag,
    unknown candidate, a --resume of other settings) is one line and exit status 2."""
    p = parser()
    args = p.parse_args(argv)

    def go() -> None:
        cands = select(args.only)
        if args.list:
            for c in cands:
                print(f"{c.name:15s} {c.why}\n{'':15s} {describe(c.preset)}")
            return
        if args.cost:
            run_cost(cands, args)
        elif args.end_to_end:
            for c in cands:
                run_end_to_end(c, args)
        else:
            for c in cands:
                with cli.user_errors(f"--points {args.points} ({c.name})"):
                    curve_every(c.preset.train.steps, args.points, c.preset.train.log_every)
            if str(args.compile_cache).lower() != "none":
                enable_compilation_cache(args.compile_cache)
            run_train(cands, args)

    cli.user_errors_exit(p.prog, go)


if __name__ == "__main__":
    main(sys.argv[1:])
