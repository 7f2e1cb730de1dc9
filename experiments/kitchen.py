"""Long-horizon kitchen: scripted demos -> BeT, VQ-BeT, Wavelet-BeT over vmapped seeds -> MJX eval.

    python -m experiments.kitchen --seeds 3                 # quick preset: 2-core CPU, minutes
    python -m experiments.kitchen --seeds 3 --ablation      # + Tables 5/6 (non-causal, Haar, DB2)
    python -m experiments.kitchen --seeds 3 --preset paper --max-seconds 540 --out runs/k --resume
    python -m experiments.kitchen collect --n-demos 566 --data kitchen_demos.npz

Re-creates the Kitchen columns of the paper's Table 1 (P(at least N tasks), N = 1..5) and
Table 2 (task-sequence entropy) and, with --ablation, Tables 5 and 6, on our MJX kitchen
(envs/kitchen.py) with our scripted demonstrator (envs/kitchen_expert.py). This is an MJX
re-creation with primitive geoms and a sphere end effector, NOT the Franka (relay) kitchen and
not its 566 human demos, so the paper's numbers are printed only as labelled reference rows.

Per seed, every method is rolled out in N parallel 280-step episodes (all seeds and envs in one
compiled program per method; every method sees the same reset states). Reported: mean ± sample
std (ddof=1) over seeds of T_N = fraction of rollouts that completed at least N distinct tasks,
and the entropy of the empirical distribution of completed-task-order strings over all rollouts
(BeT's metric; in BITS, log2, as BeT's `compute_task_entropy`; nats are listed too). The demos'
own entropy (bits) is the "Demonstrations" row. Outputs in the run directory printed last:
table1/table2(/table5/table6) .md/.csv/.json, results.json, results.csv (per seed),
<method>/task_orders.npz, bar chart of T1..T5, most frequent task orders, training curves.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import jax
import numpy as np

from envs import kitchen as K
from envs import kitchen_expert, kitchen_tasks
from envs.kitchen_tasks import order_counts
from experiments import cli, plots, rundir
from experiments.tables import Cell, Table
from wpjax import data as wdata
from wpjax import stats
from wpjax.algos import bet, vqbet
from wpjax.nn import MinGPTConfig, WaveletConfig
from wpjax.train import TrainConfig, epochs_to_steps, fit

METHOD_NAMES = {
    "bet": "BeT",
    "vqbet": "VQ-BeT",
    "wavelet_bet": "Wavelet-BeT (ours)",
    "wavelet_noncausal": "Wavelet-BeT, non-causal conv",
    "wavelet_haar": "Wavelet-BeT, fixed Haar",
    "wavelet_db2": "Wavelet-BeT, fixed DB2",
}
MAIN_METHODS = ("bet", "vqbet", "wavelet_bet")
ABLATION_METHODS = ("wavelet_noncausal", "wavelet_haar", "wavelet_db2")
T_COLS = ("T1", "T2", "T3", "T4", "T5")
ENT_COL, NATS_COL, DISTINCT_COL = "entropy (bits)", "entropy (nats)", "distinct orders"

# The paper's numbers (wavelet_policy.tex), mean ± std over 3 seeds, on the original Franka
# kitchen with its 566 human demos: (mean, std) per T1..T5.
PAPER_T = {
    "bet": ((0.948, 0.034), (0.773, 0.065), (0.562, 0.095), (0.275, 0.066), (0.027, 0.023)),
    "vqbet": ((0.950, 0.021), (0.775, 0.046), (0.559, 0.105), (0.306, 0.057), (0.029, 0.020)),
    "wavelet_bet": ((0.953, 0.020), (0.775, 0.057), (0.563, 0.063), (0.339, 0.071),
                    (0.041, 0.027)),
    # Table 5 "Conv" (non-causal P/U/P-hat/U-hat), Table 6 "Haar" and "DB2"
    "wavelet_noncausal": ((0.494, 0.099), (0.259, 0.091), (0.112, 0.057), (0.033, 0.022),
                          (0.002, 0.004)),
    "wavelet_haar": ((0.884, 0.055), (0.668, 0.217), (0.535, 0.096), (0.265, 0.078),
                     (0.029, 0.022)),
    "wavelet_db2": ((0.831, 0.093), (0.666, 0.114), (0.473, 0.110), (0.225, 0.079),
                    (0.029, 0.036)),
}
# Table 2 (Kitchen entropy, bits): methods mean ± std over 3 seeds; demos a single number
PAPER_ENTROPY = {"bet": (2.506, 0.078), "vqbet": (2.508, 0.075), "wavelet_bet": (2.511, 0.069)}
PAPER_DEMO_ENTROPY = 2.96
# labels of the paper's rows
PAPER_LABEL = {"bet": "BeT", "vqbet": "VQ-BeT", "wavelet_bet": "Ours",
               "wavelet_noncausal": "Conv", "wavelet_haar": "Haar", "wavelet_db2": "DB2"}
EXPERT_TAG = "v3"  # bump when the demonstrator's distribution changes (cache file names)


# ----------------------------------------------------------------------------- presets


@dataclasses.dataclass(frozen=True)
class KitchenPreset:
    """Everything one kitchen run needs (frozen; see `quick`, `paper` and `tiny`).

    `policies` holds the main methods' configs; the ablations are derived from `wavelet_bet`
    (`ablation_config`). Training length per method is `epochs` (converted to optimiser steps
    from the dataset's training windows) or, when a method has no entry, `train.steps`.
    """

    name: str
    n_demos: int
    policies: tuple[tuple[str, Any], ...]
    train: TrainConfig
    n_eval_envs: int  # parallel rollouts per seed
    epochs: tuple[tuple[str, float], ...] = ()
    expert_batch: int = 128
    top_k: int = 10  # task orders in the plot

    def policy_config(self, method: str) -> Any:
        """Config (BeTConfig / VQBeTConfig) of `method`, ablations derived from wavelet_bet."""
        base = dict(self.policies)
        if method in base:
            return base[method]
        if method in ABLATION_METHODS:
            return ablation_config(base["wavelet_bet"], method)
        raise KeyError(f"method {method!r} not in preset {self.name!r}")

    def train_config(self, method: str, n_windows: int, steps: int | None = None) -> TrainConfig:
        """TrainConfig of `method`: `steps` if given, else epochs over `n_windows`, else preset."""
        if steps is None:
            ep = dict(self.epochs)
            ep_m = ep.get(method, ep.get("wavelet_bet") if method in ABLATION_METHODS else None)
            if ep_m is not None:
                steps = epochs_to_steps(n_windows, self.train.batch_size, ep_m)
        if steps is None:
            return self.train
        return dataclasses.replace(self.train, steps=int(steps),
                                   ckpt_every=min(self.train.ckpt_every, int(steps)))


def ablation_config(cfg: bet.BeTConfig, method: str) -> bet.BeTConfig:
    """Wavelet-BeT ablation: non-causal P/U convs (Table 5) or fixed Haar / DB2 lifting (Table 6).

    Splitters, converters and fusers stay learnable (as in the paper).
    """
    if not isinstance(cfg.trunk, WaveletConfig):
        raise TypeError(f"ablations need a WaveletConfig trunk, got {type(cfg.trunk).__name__}")
    change = {"wavelet_noncausal": {"causal": False}, "wavelet_haar": {"lifting": "haar"},
              "wavelet_db2": {"lifting": "db2"}}
    if method not in change:
        raise ValueError(f"method must be one of {list(change)}, got {method!r}")
    return dataclasses.replace(cfg, trunk=dataclasses.replace(cfg.trunk, **change[method]))


def quick() -> KitchenPreset:
    """2-core CPU, a few minutes: tiny trunks, 100 demos, 300 steps, 64 envs per seed."""
    common_bet = dict(n_bins=16, window=10, offset_scale=100.0)
    return KitchenPreset(
        name="quick",
        n_demos=100,
        policies=(
            ("bet", bet.BeTConfig(trunk=MinGPTConfig.quick(), **common_bet)),
            ("vqbet", vqbet.VQBeTConfig(
                trunk=MinGPTConfig.quick(out_dim=32), window=10, vq_codes=8, vq_steps=300)),
            ("wavelet_bet", bet.BeTConfig(trunk=WaveletConfig.quick(), **common_bet)),
        ),
        train=dataclasses.replace(
            TrainConfig.quick(), steps=300, batch_size=64, lr=1e-3, weight_decay=0.01,
            grad_clip=1.0, log_every=50, ckpt_every=300, val_fraction=0.0,
        ),
        n_eval_envs=64,
        expert_batch=50,
        top_k=8,
    )


def tiny() -> KitchenPreset:
    """Smoke test (the test suite): 1-level 8-wide trunks, window 4, 6 demos, 10 steps, 8 envs."""
    gpt = MinGPTConfig.quick(n_layer=1, n_head=1, n_embd=8)
    wav = WaveletConfig.quick(n_levels=1, n_head=1, n_embd=8)
    common_bet = dict(n_bins=4, window=4, offset_scale=10.0, kmeans_iters=5)
    return KitchenPreset(
        name="tiny",
        n_demos=6,
        policies=(
            ("bet", bet.BeTConfig(trunk=gpt, **common_bet)),
            ("vqbet", vqbet.VQBeTConfig(
                trunk=dataclasses.replace(gpt, out_dim=8), window=4, feat_dim=8,
                head_hidden=(8,), vq_codes=4, vq_latent=8, vq_hidden=(8,), vq_steps=5,
                vq_batch=32)),
            ("wavelet_bet", bet.BeTConfig(trunk=wav, **common_bet)),
        ),
        train=dataclasses.replace(
            TrainConfig.quick(), steps=10, batch_size=16, lr=1e-3, log_every=5, ckpt_every=10,
            val_fraction=0.0,
        ),
        n_eval_envs=8,
        expert_batch=6,
        top_k=5,
    )


def paper() -> KitchenPreset:
    """The paper's settings (GPU): 566 demos; BeT MinGPT 6/6/120, Wavelet-BeT 4 levels / 120,
    VQ-BeT 2 x 16 codes + GPT 6/6/120; window 10, 64 bins, offset scale 1000; AdamW 1e-4
    (BeT's optimiser for all), batch 64; BeT and VQ-BeT 50 epochs, Wavelet-BeT (and its
    ablations) 100 epochs as its official scripts; 1,000 rollouts per seed."""
    return KitchenPreset(
        name="paper",
        n_demos=566,
        policies=(("bet", bet.kitchen()), ("vqbet", vqbet.kitchen()),
                  ("wavelet_bet", bet.kitchen_wavelet())),
        train=TrainConfig.bet_kitchen(),
        epochs=(("bet", 50.0), ("vqbet", 50.0), ("wavelet_bet", 100.0)),
        n_eval_envs=1000,
        expert_batch=283,
        top_k=10,
    )


PRESETS = {"quick": quick, "paper": paper, "tiny": tiny}


def make_policy(method: str, cfg: Any):
    """Policy of `method` (VQ-BeT or BeT with the given trunk)."""
    return vqbet.make_policy(cfg) if method == "vqbet" else bet.make_policy(cfg)


# ----------------------------------------------------------------------------- data


def default_data_path(n_demos: int, seed: int) -> Path:
    """Cache file of the scripted demos: runs/kitchen/demos/expert-<tag>-<n>-seed<k>.npz."""
    return rundir.RUNS / "kitchen" / "demos" / f"expert-{EXPERT_TAG}-{n_demos}-seed{seed}.npz"


def demo_orders(ds: wdata.EpisodeDataset) -> list[list[int]] | None:
    """Task orders of the dataset's episodes from its meta (None when the meta has none)."""
    try:
        orders = ds.meta_dict().get("task_orders")
    except (json.JSONDecodeError, TypeError, AttributeError):
        return None
    if orders is None or len(orders) != ds.n_episodes:
        return None
    return [list(map(int, o)) for o in orders]


def first_episodes(ds: wdata.EpisodeDataset, n: int) -> wdata.EpisodeDataset:
    """The first `n` episodes of `ds` (meta task_orders cut to match)."""
    if n >= ds.n_episodes:
        return ds
    sub = ds.select_episodes(np.arange(n))
    meta = ds.meta_dict()
    if isinstance(meta.get("task_orders"), list):
        meta["task_orders"] = meta["task_orders"][:n]
    return dataclasses.replace(sub, meta=json.dumps(meta))


def load_or_collect(
    path: Path, n_demos: int, *, seed: int, batch: int, progress: bool = True
) -> wdata.EpisodeDataset:
    """Demo dataset at `path` (first `n_demos` episodes); collected and saved when missing."""
    if path.exists():
        with cli.user_errors(f"--data {path}", "pass a demo .npz written by `python -m "
                             "experiments.kitchen collect`, or a new --data path to collect"):
            ds = wdata.load_npz(path)
        if ds.n_episodes < n_demos:
            raise SystemExit(f"{path} holds {ds.n_episodes} demos, fewer than the {n_demos} "
                             "asked for; delete it or pass --n-demos")
        try:
            expert = ds.meta_dict().get("expert_config", {})
        except (json.JSONDecodeError, AttributeError):
            expert = {}
        cur = dataclasses.asdict(kitchen_expert.ExpertConfig())
        if expert and expert.get("temperature") != cur["temperature"]:
            print(f"warning: {path} was collected with a different demonstrator "
                  f"(temperature {expert.get('temperature')}, now {cur['temperature']})",
                  flush=True)
        return first_episodes(ds, n_demos)
    print(f"collecting {n_demos} scripted kitchen demos into {path} ...", flush=True)
    t0 = time.time()
    raw = kitchen_expert.collect(n_demos, key=jax.random.PRNGKey(seed), batch=batch,
                                 progress=progress)
    ds = wdata.EpisodeDataset.create(raw["obs"], raw["action"], raw["episode_ends"],
                                     raw["state"], raw["meta"])
    path.parent.mkdir(parents=True, exist_ok=True)
    wdata.save_npz(path, ds)
    meta = json.loads(raw["meta"])
    print(f"  {ds.n_episodes} demos from {meta['n_tried']} attempts "
          f"(success {meta['success_rate']:.3f}), {ds.obs.shape[0]} steps, task-order entropy "
          f"{kitchen_expert.demo_entropy(raw):.3f} bits, in {time.time() - t0:.0f} s", flush=True)
    return ds


def n_train_windows(policy: Any, train: TrainConfig, ds: wdata.EpisodeDataset) -> int:
    """Training windows `fit` will sample from (after its validation split)."""
    train_ds, _ = wdata.split_episodes(ds, train.val_fraction, seed=train.split_seed)
    return wdata.make_window_index(train_ds.episode_ends, policy.window, policy.pad_before,
                                   policy.pad_after).n_windows


# ----------------------------------------------------------------------------- metrics


def seed_metrics(orders: np.ndarray) -> dict[str, np.ndarray]:
    """(n_seeds, n_envs, max_tasks) -1-padded task ids -> the tables' columns per seed
    (T1..T5, bits, nats, distinct), each (S,): `envs.kitchen_tasks.seed_metrics`."""
    m = kitchen_tasks.seed_metrics(orders)
    return {**{c: m[c] for c in T_COLS}, ENT_COL: m["entropy_bits"],
            NATS_COL: m["entropy_nats"], DISTINCT_COL: m["n_sequences"]}


def evaluate_method(env: K.KitchenEnv, policy: Any, params: Any, *, n_envs: int,
                    key: jax.Array) -> np.ndarray:
    """Roll out seed-stacked `params` on `n_envs` envs per seed -> task orders (S, n_envs, 7)
    (episode length, keys and success as the env's `eval_spec` says)."""
    from wpjax.evaluate import rollout_seeds

    rec = rollout_seeds(env, policy, params, n_envs=n_envs, key=key)
    rec = jax.device_get(rec)
    orders = np.asarray(rec.final_info["task_order"], np.int32)
    n_done = np.asarray(rec.final_info["n_done"])
    if not np.array_equal((orders >= 0).sum(-1), n_done):
        raise RuntimeError("env info inconsistent: task_order and n_done disagree")
    return orders


# ----------------------------------------------------------------------------- tables


def make_tables(
    results: dict[str, dict[str, np.ndarray]], *, demo_bits: float | None, n_demos: int,
    n_envs: int, n_seeds: int, preset: str,
) -> dict[str, Table]:
    """Tables 1 and 2 (and 5, 6 when ablation results are present) with paper reference rows."""
    base_note = (
        "MJX re-creation of the relay kitchen (primitive geoms, sphere end effector, scripted "
        "demos), NOT the Franka kitchen: rows marked (paper, reference) are the paper's numbers "
        "on the original env and human demos, for reference only. Measured rows: mean ± sample "
        f"std (ddof=1) over {n_seeds} seeds, {n_envs} rollouts of 280 steps per seed."
    )
    t_note = base_note + " T_N = fraction of rollouts that completed at least N distinct tasks."
    tables: dict[str, Table] = {}
    main = [m for m in MAIN_METHODS if m in results]
    if main:
        t1 = Table(
            title=f"Table 1 (Kitchen): P(at least N tasks), preset {preset}",
            columns=list(T_COLS), note=t_note)
        for m in main:
            t1.add(METHOD_NAMES[m], {c: results[m][c] for c in T_COLS})
        for m in main:
            t1.add_reference(PAPER_LABEL[m], {c: Cell(mean=v[0], std=v[1], n=3)
                                              for c, v in zip(T_COLS, PAPER_T[m])})
        tables["table1"] = t1
        t2 = Table(
            title=f"Table 2 (Kitchen): task-sequence entropy, preset {preset}",
            columns=[ENT_COL, NATS_COL, DISTINCT_COL],
            note=base_note + " Entropy of the empirical distribution of completed-task-order "
                 "strings over all rollouts (a rollout with no task is the empty string), in "
                 "bits (log2, BeT's compute_task_entropy, the base of the paper's 2.96); nats "
                 f"for comparison. Demonstrations: our {n_demos} scripted demos (one number).")
        for m in main:
            t2.add(METHOD_NAMES[m], {k: results[m][k] for k in (ENT_COL, NATS_COL, DISTINCT_COL)})
        if demo_bits is not None:
            t2.add(f"Demonstrations (ours, {n_demos})",
                   {ENT_COL: demo_bits, NATS_COL: demo_bits * np.log(2.0)})
        for m in main:
            mean, std = PAPER_ENTROPY[m]
            t2.add_reference(PAPER_LABEL[m], {ENT_COL: Cell(mean=mean, std=std, n=3)})
        t2.add_reference("Demonstrations", {ENT_COL: PAPER_DEMO_ENTROPY})
        tables["table2"] = t2
    ours = "wavelet_bet" in results
    if "wavelet_noncausal" in results:
        t5 = Table(
            title=f"Table 5 (Kitchen): causal vs non-causal convolution, preset {preset}",
            columns=list(T_COLS), note=t_note + " Non-causal: 'same'-padded P/U/P-hat/U-hat.")
        t5.add("Conv (Wavelet-BeT, non-causal)",
               {c: results["wavelet_noncausal"][c] for c in T_COLS})
        if ours:
            t5.add("Causal (Wavelet-BeT)", {c: results["wavelet_bet"][c] for c in T_COLS})
        for m, label in (("wavelet_noncausal", "Conv"), ("wavelet_bet", "Causal")):
            t5.add_reference(label, {c: Cell(mean=v[0], std=v[1], n=3)
                                     for c, v in zip(T_COLS, PAPER_T[m])})
        tables["table5"] = t5
    if "wavelet_haar" in results or "wavelet_db2" in results:
        t6 = Table(
            title=f"Table 6 (Kitchen): fixed vs learnable wavelet, preset {preset}",
            columns=list(T_COLS),
            note=t_note + " Haar / DB2: fixed lifting steps in place of P/U/P-hat/U-hat; "
                 "splitters, converters and fusers stay learnable.")
        for m, label in (("wavelet_haar", "Haar"), ("wavelet_db2", "DB2"),
                         ("wavelet_bet", "Ours (learnable)")):
            if m in results:
                t6.add(label, {c: results[m][c] for c in T_COLS})
        for m in ("wavelet_haar", "wavelet_db2", "wavelet_bet"):
            t6.add_reference(PAPER_LABEL[m], {c: Cell(mean=v[0], std=v[1], n=3)
                                              for c, v in zip(T_COLS, PAPER_T[m])})
        tables["table6"] = t6
    return tables


# ----------------------------------------------------------------------------- run


def _preset(args: argparse.Namespace) -> KitchenPreset:
    """The `--preset` with `--n-demos` (`--steps` goes to `train_config`; the parser checks
    both)."""
    preset = PRESETS[args.preset]()
    if args.n_demos is not None:
        preset = dataclasses.replace(preset, n_demos=args.n_demos)
    return preset


def _methods(args: argparse.Namespace) -> list[str]:
    methods = list(args.methods) if args.methods else list(MAIN_METHODS)
    if args.ablation:
        if "wavelet_bet" not in methods:
            methods.append("wavelet_bet")  # the "Causal" / "Ours" row of Tables 5 and 6
        methods += [m for m in ABLATION_METHODS if m not in methods]
    unknown = [m for m in methods if m not in METHOD_NAMES]
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; choose from {list(METHOD_NAMES)}")
    return list(dict.fromkeys(methods))


def run(args: argparse.Namespace) -> Path:
    """Collect/load demos, train, evaluate and report; returns the run directory."""
    t0 = time.time()
    preset = _preset(args)
    methods = _methods(args)
    seeds = list(range(cli.check_seeds(args.seeds)))
    n_envs = preset.n_eval_envs if args.n_envs is None else args.n_envs
    run_dir = rundir.make_run_dir("kitchen", preset.name, out=args.out, resume=args.resume)
    print(f"run directory: {run_dir}", flush=True)
    data_path = Path(args.data) if args.data else default_data_path(preset.n_demos,
                                                                     args.data_seed)
    dataset = load_or_collect(data_path, preset.n_demos, seed=args.data_seed,
                              batch=preset.expert_batch)
    if dataset.obs.shape[1] != 14 or dataset.action.shape[1] != 3:
        raise SystemExit(f"the MJX kitchen needs obs (N, 14) and action (N, 3); got "
                         f"{dataset.obs.shape}, {dataset.action.shape}")
    orders_demo = demo_orders(dataset)
    demo_bits = None if orders_demo is None else K.task_sequence_entropy(orders_demo, base=2)
    if demo_bits is not None:
        print(f"demos: {dataset.n_episodes} episodes, {dataset.obs.shape[0]} steps, task-order "
              f"entropy {demo_bits:.3f} bits", flush=True)

    env = K.KitchenEnv(K.KitchenConfig())
    eval_key = jax.random.PRNGKey(args.eval_seed)
    results: dict[str, dict[str, np.ndarray]] = {}
    orders_by: dict[str, np.ndarray] = {}
    timing: dict[str, dict[str, float]] = {}
    curves: dict[str, Path] = {}
    for method in methods:
        cfg = preset.policy_config(method)
        policy = make_policy(method, cfg)
        train_cfg = preset.train_config(method, n_train_windows(policy, preset.train, dataset),
                                        args.steps)
        mdir = run_dir / method
        cached = mdir / "task_orders.npz"
        curves[METHOD_NAMES[method]] = mdir / "metrics.jsonl"
        if args.resume and cached.exists():
            z = np.load(cached)
            if int(z["n_envs"]) == n_envs and list(z["seeds"]) == seeds:
                print(f"{METHOD_NAMES[method]}: evaluated before, reusing {cached}", flush=True)
                orders_by[method] = z["task_order"]
                results[method] = seed_metrics(z["task_order"])
                timing[method] = {"train_s": float(z["train_s"]), "eval_s": float(z["eval_s"]),
                                  "steps": int(z["steps"])}
                continue
        print(f"training {METHOD_NAMES[method]}: {train_cfg.steps} steps x {len(seeds)} seeds "
              f"(batch {train_cfg.batch_size})", flush=True)
        t_train = time.time()
        fr = fit(policy, train_cfg, dataset, seeds=seeds, run_dir=mdir, resume=args.resume,
                 max_seconds=None if args.max_seconds is None
                 else args.max_seconds - (time.time() - t0))
        t_train = time.time() - t_train
        if not fr.finished:
            rundir.save_status(run_dir, finished=False, method=method, step=fr.step,
                               steps=train_cfg.steps)
            print(f"{method}: stopped at step {fr.step}/{train_cfg.steps} (time budget); "
                  f"rerun with --resume --out {run_dir} to continue", flush=True)
            rundir.finish(run_dir, t0=t0)
            return run_dir
        params = fr.trainer.eval_params(fr.states)
        print(f"evaluating {METHOD_NAMES[method]} on {n_envs} envs x {len(seeds)} seeds ...",
              flush=True)
        t_eval = time.time()
        orders = evaluate_method(env, policy, params, n_envs=n_envs, key=eval_key)
        t_eval = time.time() - t_eval
        np.savez(cached, task_order=orders, n_envs=n_envs, seeds=np.asarray(seeds),
                 train_s=t_train, eval_s=t_eval, steps=train_cfg.steps)
        orders_by[method] = orders
        results[method] = seed_metrics(orders)
        timing[method] = {"train_s": t_train, "eval_s": t_eval, "steps": train_cfg.steps}
        r = results[method]
        print("  " + "  ".join(f"{c} {r[c].mean():.3f}" for c in T_COLS)
              + f"  entropy {r[ENT_COL].mean():.3f} bits  [train {t_train:.0f} s, "
              f"eval {t_eval:.0f} s]", flush=True)

    tables = make_tables(results, demo_bits=demo_bits, n_demos=dataset.n_episodes,
                         n_envs=n_envs, n_seeds=len(seeds), preset=preset.name)
    for stem, table in tables.items():
        table.save(run_dir, stem)
        print(table.to_markdown())

    plot_results(run_dir, results, orders_by, orders_demo, curves, preset.top_k)
    rows = []
    for m in methods:
        for i, s in enumerate(seeds):
            rows.append({"method": m, "seed": s,
                         **{k: float(v[i]) for k, v in results[m].items()}})
    rundir.save_csv(run_dir / "results.csv", rows)
    rundir.save_json(run_dir / "results.json", {
        "env": "MJX kitchen re-creation (envs/kitchen.py), not the Franka kitchen",
        "preset": preset.name, "seeds": seeds, "n_envs": n_envs, "methods": methods,
        "entropy_base": "bits (log2), as BeT's compute_task_entropy",
        "per_seed": {m: {k: v.tolist() for k, v in results[m].items()} for m in methods},
        "top_orders": {m: order_counts(orders_by[m])[:preset.top_k] for m in methods},
        "timing_s": timing,
        "demos": {"path": str(data_path), "episodes": dataset.n_episodes,
                  "steps": int(dataset.obs.shape[0]), "entropy_bits": demo_bits,
                  "top_orders": None if orders_demo is None else Counter(
                      K.order_string(o) for o in orders_demo).most_common(preset.top_k)},
        "paper_reference": {"T": PAPER_T, "entropy_bits": PAPER_ENTROPY,
                            "demo_entropy_bits": PAPER_DEMO_ENTROPY},
        "run": rundir.run_info(t0),
    })
    rundir.save_status(run_dir, finished=True)
    rundir.finish(run_dir, t0=t0)
    return run_dir


def plot_results(run_dir: Path, results: dict, orders_by: dict, orders_demo: Any,
                 curves: dict, top_k: int) -> None:
    """Bar charts of T1..T5 (main and ablation), most frequent task orders, training curves."""
    def series(ms):  # {method: (means, sample stds) over seeds of T1..T5}
        out = {}
        for m in ms:
            cols = [stats.mean_std(results[m][c]) for c in T_COLS]
            out[METHOD_NAMES[m]] = ([float(a) for a, _ in cols], [float(s) for _, s in cols])
        return out

    main = [m for m in MAIN_METHODS if m in results]
    abl = [m for m in ("wavelet_bet",) + ABLATION_METHODS if m in results
           and any(a in results for a in ABLATION_METHODS)]
    for name, ms in (("t_bars", main), ("t_bars_ablation", abl)):
        if ms:
            plots.plot_bars(list(T_COLS), series(ms), run_dir / f"{name}.png",
                            ylabel="P(at least N tasks)",
                            title="MJX kitchen: mean ± std over seeds",
                            reference={f"{PAPER_LABEL[m]} paper": [v[0] for v in PAPER_T[m]]
                                       for m in ms})
    title = "most frequent task orders (b t l s h m k), all seeds pooled"
    counts = {METHOD_NAMES[m]: order_counts(orders_by[m]) for m in MAIN_METHODS if m in orders_by}
    if orders_demo is not None:
        counts = {"Demonstrations (ours)": Counter(K.order_string(o) for o in orders_demo)
                  .most_common(), **counts}
    if counts:
        plots.plot_top_sequences(counts, run_dir / "task_orders.png", k=top_k, title=title)
    counts = {METHOD_NAMES[m]: order_counts(orders_by[m]) for m in ABLATION_METHODS
              if m in orders_by}
    if counts:
        plots.plot_top_sequences(counts, run_dir / "task_orders_ablation.png", k=top_k,
                                 title=title)
    plots.plot_training_curves(curves, run_dir / "training_curves.png")


def parser() -> argparse.ArgumentParser:
    """CLI flags (shared ones from experiments.cli)."""
    p = cli.ArgumentParser(
        prog="python -m experiments.kitchen", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[cli.parent_parser(default_preset="quick", presets=list(PRESETS),
                                   methods=list(METHOD_NAMES),
                                   default_methods=MAIN_METHODS)],
        epilog="presets: quick = 2-core CPU in minutes (tiny trunks, 100 demos, 300 steps, 64 "
               "envs); paper = the paper's hyperparameters on a GPU (566 demos, 1,000 envs, "
               "resumable); tiny = seconds-scale smoke test used by the tests. methods: "
               + ", ".join(f"{k} ({v})" for k, v in METHOD_NAMES.items())
               + f"; default {','.join(MAIN_METHODS)}, --ablation adds "
               + ",".join(ABLATION_METHODS) + ". " + cli.EPILOG,
    )
    cli.add_demo_flags(
        p, demos="scripted", default_data=f"runs/kitchen/demos/expert-{EXPERT_TAG}-<n>-seed<k>.npz",
        n_demos_help="scripted demos to collect/use (default: the preset's; the first n "
                     "episodes of --data)",
        eval_seed_help="seed of the evaluation resets and policy sampling",
        steps_help="training steps of every method (default: the preset's; paper: epochs)",
    )
    p.add_argument("--ablation", action="store_true",
                   help="also run Tables 5/6: Wavelet-BeT with non-causal convs, fixed Haar and "
                        "fixed DB2 lifting (adds wavelet_bet as their reference row)")
    return p


def main(argv: list[str] | None = None) -> None:
    """Entry point of `python -m experiments.kitchen`: a user error (bad flag or file) is one
    line and exit status 2."""
    p = parser()
    args = p.parse_args(argv)

    def go() -> None:
        if args.command == "collect":
            preset = _preset(args)
            cli.collect_command(
                args.data, f"kitchen_expert_{preset.n_demos}.npz", lambda path: load_or_collect(
                    path, preset.n_demos, seed=args.data_seed, batch=preset.expert_batch))
            return
        run(args)

    cli.user_errors_exit(p.prog, go)


if __name__ == "__main__":
    main(sys.argv[1:])
