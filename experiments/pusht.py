"""Push-T end to end: expert demos -> DP-Transformer and DP-Wavelet over vmapped seeds -> MJX eval.

    python -m experiments.pusht                      # quick preset: 2-core CPU, ~10 minutes
    python -m experiments.pusht --seeds 3 --preset paper --max-seconds 540 --out runs/pt --resume
    python -m experiments.pusht collect --n-demos 200 --data demos.npz
    python -m experiments.pusht --zarr pusht_cchi_v7_replay.zarr   # train on DP's original demos
    python -m experiments.pusht --resume --out DIR --dtype bfloat16  # re-evaluate in bf16

Re-creates the Push-T column of the paper's Table 3 on our own MJX Push-T (envs/pusht.py) with
our own scripted expert (envs/pusht_expert.py): it is not the original pymunk env and not the
original human demos, so the paper's numbers are printed only as references. Per seed we report
the mean max-coverage score (Diffusion Policy's Push-T metric: per episode the max over time of
clip(coverage / 0.95, 0, 1)) and the success rate (coverage > 0.95 at some step), on N random
starts and on the 50 starts of the original evaluation protocol (the states DP's PushTEnv draws
for its test seeds 100000..100049, set with the original's legacy reset). Tables, JSON/CSV,
training curves, a coverage histogram and rollout strips/GIFs land in the run directory that
is printed last. Each finished method also leaves `<method>/eval.npz` (a few hundred KB): with
`--resume` a method whose eval.npz matches the settings is neither trained nor evaluated again,
so copying those files (without the large checkpoints) is enough to continue a run elsewhere.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import pusht as P
from envs import pusht_expert
from experiments import cli, plots, rundir
from experiments.tables import Cell, Table
from wpjax import data as wdata
from wpjax import viz
from wpjax.algos import diffusion
from wpjax.nn import DPWaveletConfig, TDiffConfig
from wpjax.sampling import SamplingOptions
from wpjax.train import TrainConfig, fit

METHOD_NAMES = {"dp_t": "DP-Transformer", "dp_wavelet": "DP-Wavelet"}
# The paper's Table 3 (Push-T column), mean ± std over 3 seeds, on the original env and data.
PAPER = {"dp_t": (0.942, 0.014), "dp_wavelet": (0.958, 0.016)}
PROTOCOL_SEED = 100_000  # DP's Push-T eval: test_start_seed 100000, 50 test episodes


@dataclasses.dataclass(frozen=True)
class PushTPreset:
    """Everything one Push-T run needs (frozen; see `quick` and `paper`)."""

    name: str
    n_demos: int
    policies: tuple[tuple[str, diffusion.DiffusionConfig], ...]
    train: TrainConfig
    n_eval_envs: int  # random starts per seed
    n_protocol: int = 50  # the original protocol's starts per seed
    # how the evaluation samples every method (its `gelu` only where the trunk has the field)
    eval_sampling: SamplingOptions = SamplingOptions(sampler="ddim", denoising_steps=10)
    expert_batch: int = 32
    n_record: int = 4

    def policy_config(self, method: str) -> diffusion.DiffusionConfig:
        """Training config of `method` ('dp_t' or 'dp_wavelet')."""
        return dict(self.policies)[method]


def quick() -> PushTPreset:
    """2-core CPU in about 10 minutes: small DP-T / DP-Wavelet (32 wide, 2 layers), horizon 8
    (2 obs, 4 actions), 24 demos, 1000 steps, 64 + 50 envs per seed, DDIM-10.

    (DP's horizon 16 makes the CPU train step of DP-Wavelet about 8x slower than DP-T's: its
    P/U stacks grow to 4 dilated convs each, see docs/networks.md.)
    """
    small = dict(horizon=8, n_obs_steps=2, n_layer=2, n_head=2, n_emb=32)
    horizons = dict(horizon=8, n_obs_steps=2, n_action_steps=4)
    dp_t = dataclasses.replace(diffusion.pusht(), trunk=TDiffConfig.quick(**small), **horizons)
    dp_w = dataclasses.replace(diffusion.pusht(), trunk=DPWaveletConfig.quick(**small),
                               **horizons)
    return PushTPreset(
        name="quick",
        n_demos=24,
        policies=(("dp_t", dp_t), ("dp_wavelet", dp_w)),
        train=dataclasses.replace(
            TrainConfig.quick(), steps=1000, batch_size=64, lr=1e-3, warmup=100, cosine=True,
            weight_decay=1e-3, ema=True, log_every=100, ckpt_every=1000, val_fraction=0.0,
        ),
        n_eval_envs=64,
        n_protocol=50,
        eval_sampling=SamplingOptions(sampler="ddim", denoising_steps=10),
        expert_batch=8,
        n_record=2,
    )


def paper(steps: int = 100_000) -> PushTPreset:
    """The paper's DP-T / DP-Wavelet and DP's Push-T optimiser; GPU; resumable in chunks."""
    return PushTPreset(
        name="paper",
        n_demos=200,
        policies=(("dp_t", diffusion.pusht()), ("dp_wavelet", diffusion.pusht_wavelet())),
        train=TrainConfig.dp_pusht(steps=steps),
        n_eval_envs=1000,
        n_protocol=50,
        eval_sampling=SamplingOptions(sampler="ddpm", denoising_steps=100),
        expert_batch=256,
        n_record=4,
    )


def tiny() -> PushTPreset:
    """Seconds-scale smoke test used by the test suite: 4 steps, 4 + 2 envs, DDIM-2."""
    small = dict(horizon=8, n_obs_steps=2, n_layer=1, n_head=1, n_emb=8)
    horizons = dict(horizon=8, n_obs_steps=2, n_action_steps=4)
    return PushTPreset(
        name="tiny",
        n_demos=2,
        policies=(
            ("dp_t", dataclasses.replace(diffusion.quick(), trunk=TDiffConfig.quick(**small),
                                         **horizons)),
            ("dp_wavelet", dataclasses.replace(
                diffusion.quick(), trunk=DPWaveletConfig.quick(**small), **horizons)),
        ),
        train=dataclasses.replace(TrainConfig.quick(), steps=4, batch_size=8, log_every=2,
                                  ckpt_every=4, ema=True),
        n_eval_envs=4,
        n_protocol=2,
        eval_sampling=SamplingOptions(sampler="ddim", denoising_steps=2),
        expert_batch=2,
        n_record=1,
    )


PRESETS = {"quick": quick, "paper": paper, "tiny": tiny}


# ----------------------------------------------------------------------------- data


def load_or_collect(
    path: Path, n_demos: int, *, seed: int, batch: int, progress: bool = True
) -> wdata.EpisodeDataset:
    """Demo dataset at `path`; collected with the scripted expert (and saved) when missing."""
    if path.exists():
        with cli.user_errors(f"--data {path}", "pass a demo .npz written by `python -m "
                             "experiments.pusht collect`, or a new --data path to collect"):
            ds = wdata.load_npz(path)
        if len(ds.episode_ends) < n_demos:
            raise SystemExit(
                f"{path} holds {len(ds.episode_ends)} demos, fewer than the {n_demos} asked for; "
                "delete it or pass --n-demos"
            )
        return ds
    print(f"collecting {n_demos} expert demos into {path} ...", flush=True)
    t0 = time.time()
    raw = pusht_expert.collect(n_demos, key=jax.random.PRNGKey(seed), batch=batch)
    ds = wdata.EpisodeDataset.create(raw["obs"], raw["action"], raw["episode_ends"],
                                     raw["state"], raw["meta"])
    path.parent.mkdir(parents=True, exist_ok=True)
    wdata.save_npz(path, ds)
    meta = json.loads(raw["meta"])
    print(f"  {meta['n_success']}/{meta['n_tried']} expert episodes succeeded; "
          f"{len(ds.episode_ends)} demos, {ds.obs.shape[0]} steps in {time.time() - t0:.0f} s")
    return ds


# ----------------------------------------------------------------------------- evaluation


def protocol_starts(n: int) -> jax.Array:
    """The original protocol's starts: (n, 5) states DP's PushTEnv draws for seeds 100000+i."""
    return jnp.asarray(np.stack([P.original_seed_state(PROTOCOL_SEED + i) for i in range(n)]))


@functools.cache
def _batched_reset(env: P.PushT) -> Any:
    """`env`'s vmapped `reset_to_state`, compiled once per env: every method of a run starts
    from states of the same shape (eagerly, MJX dispatched op by op: 70 s for 6 starts)."""
    from wpjax.xla import env_jit

    return env_jit(jax.vmap(env.reset_to_state))


def evaluate_method(
    env: P.PushT, policy: Any, params: Any, preset: PushTPreset, *, n_envs: int, key: jax.Array
) -> dict[str, Any]:
    """Roll out seed-stacked `params` on `n_envs` random + the protocol starts -> per-seed metrics.

    Both sets run in one compiled program (the random starts first); every seed sees the same
    starts.
    """
    from wpjax.evaluate import rollout_seeds

    k_starts, k_policy = jax.random.split(key)
    random_starts = jax.vmap(lambda k: P.sample_initial_state(key=k))(
        jax.random.split(k_starts, n_envs))
    starts = jnp.concatenate([random_starts, protocol_starts(preset.n_protocol)])
    init = _batched_reset(env)(starts)
    rec = rollout_seeds(env, policy, params, n_envs=starts.shape[0], key=k_policy,
                        init_state=init, final_info_keys=("max_coverage",),
                        success_key="success", record_states=preset.n_record,
                        record_fn=lambda s: s.info["state"])
    rec = jax.device_get(rec)
    score, success = np.asarray(rec.max_reward), np.asarray(rec.success, np.float64)
    return {
        "score": score[:, :n_envs].mean(axis=1),
        "success": success[:, :n_envs].mean(axis=1),
        "protocol_score": score[:, n_envs:].mean(axis=1),
        "protocol_success": success[:, n_envs:].mean(axis=1),
        "max_coverage": np.asarray(rec.final_info["max_coverage"])[:, :n_envs].reshape(-1),
        "states": rec.states,
    }


EVAL_ARRAYS = ("score", "success", "protocol_score", "protocol_success", "max_coverage",
               "states", "eval_seconds")


def save_eval(path: Path, res: dict[str, Any], **meta: Any) -> Path:
    """Write one method's evaluation (`evaluate_method`'s arrays) with the settings in `meta`
    (n_envs, seeds, sampler, steps) as `<method>/eval.npz`: a small file that lets
    `--resume` skip both training and evaluation, also on another machine that has only it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **{k: np.asarray(res[k]) for k in EVAL_ARRAYS},
             **{f"meta_{k}": np.asarray(v) for k, v in meta.items()})
    return path


def load_eval(path: Path, **meta: Any) -> dict[str, Any] | None:
    """`save_eval`'s arrays when `path` exists and was written with the same `meta`, else None."""
    if not path.exists():
        return None
    with np.load(path) as z:
        same = all(f"meta_{k}" in z and np.array_equal(z[f"meta_{k}"], np.asarray(v))
                   for k, v in meta.items())
        return {k: z[k] for k in EVAL_ARRAYS} if same else None


# ----------------------------------------------------------------------------- run


def eval_config(cfg: diffusion.DiffusionConfig, preset: PushTPreset
                ) -> diffusion.DiffusionConfig:
    """`cfg` sampling as the evaluation does: `preset.eval_sampling`, its GELU form only where
    the trunk has a `gelu` field."""
    opts = preset.eval_sampling
    if opts.gelu is not None and not hasattr(cfg.trunk, "gelu"):
        opts = opts.replace(gelu=None)
    return cfg.with_sampling(opts)


def _eval_policy(cfg: diffusion.DiffusionConfig, preset: PushTPreset):
    return diffusion.make_policy(eval_config(cfg, preset))


def _sampler_name(preset: PushTPreset, cfg: diffusion.DiffusionConfig | None = None) -> str:
    """The evaluation's `SamplingOptions.label()`, for `cfg`'s trunk when given: 'ddim-10',
    'ddim-10 bfloat16', 'ddim-10 tanh-gelu', ... (also eval.npz's key)."""
    if cfg is None:
        return preset.eval_sampling.label()
    return eval_config(cfg, preset).sampling.label()


def preset_from_args(args: argparse.Namespace) -> PushTPreset:
    """The `--preset` with the flags that change it: --steps, --n-demos and the sampling
    flags (the evaluation's `eval_sampling`)."""
    preset: PushTPreset = PRESETS[args.preset]()
    if args.steps is not None:
        preset = dataclasses.replace(preset,
                                     train=dataclasses.replace(preset.train, steps=args.steps))
    if args.n_demos is not None:
        preset = dataclasses.replace(preset, n_demos=args.n_demos)
    return dataclasses.replace(preset,
                               eval_sampling=cli.sampling_options(args, preset.eval_sampling))


def run(args: argparse.Namespace) -> Path:
    """Train, evaluate and report; returns the run directory."""
    t0 = time.time()
    preset = preset_from_args(args)
    methods = args.methods or [m for m, _ in preset.policies]
    unknown = [m for m in methods if m not in METHOD_NAMES]
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; choose from {list(METHOD_NAMES)}")
    seeds = list(range(cli.check_seeds(args.seeds)))
    run_dir = rundir.make_run_dir("pusht", preset.name, out=args.out, resume=args.resume)
    print(f"run directory: {run_dir}", flush=True)
    if args.zarr is not None:
        with cli.user_errors(f"--zarr {args.zarr}", "pass Diffusion Policy's "
                             "pusht_cchi_v7_replay.zarr folder"):
            dataset = wdata.load_zarr(args.zarr)
    else:
        data_path = args.data or (rundir.RUNS / "pusht" / "demos" /
                                  f"expert-{preset.n_demos}-seed{args.data_seed}.npz")
        dataset = load_or_collect(Path(data_path), preset.n_demos, seed=args.data_seed,
                                  batch=preset.expert_batch)
    if dataset.obs.shape[1] != 20 or dataset.action.shape[1] != 2:
        raise SystemExit(f"Push-T needs obs (N, 20) and action (N, 2); got {dataset.obs.shape}, "
                         f"{dataset.action.shape}")

    env = P.PushT()
    n_envs = preset.n_eval_envs if args.n_envs is None else args.n_envs
    results: dict[str, Any] = {}
    curves = {}
    for method in methods:
        cfg = preset.policy_config(method)
        policy = diffusion.make_policy(cfg)
        mdir = run_dir / method
        curves[METHOD_NAMES[method]] = mdir / "metrics.jsonl"
        meta = dict(n_envs=n_envs, seeds=seeds, steps=preset.train.steps,
                    sampler=_sampler_name(preset, cfg))
        res = load_eval(mdir / "eval.npz", **meta) if args.resume else None
        if res is not None:
            print(f"{METHOD_NAMES[method]}: evaluated before, reusing {mdir / 'eval.npz'}",
                  flush=True)
            results[method] = res
            continue
        fr = fit(policy, preset.train, dataset, seeds=seeds, run_dir=mdir, resume=args.resume,
                 max_seconds=None if args.max_seconds is None
                 else args.max_seconds - (time.time() - t0))
        if not fr.finished:
            rundir.save_status(run_dir, finished=False, method=method, step=fr.step)
            print(f"{method}: stopped at step {fr.step}/{preset.train.steps} (time budget); "
                  f"rerun with --resume --out {run_dir} to continue", flush=True)
            rundir.finish(run_dir, t0=t0)
            return run_dir
        params = fr.trainer.eval_params(fr.states)
        print(f"evaluating {METHOD_NAMES[method]} on {n_envs} + {preset.n_protocol} envs "
              f"x {len(seeds)} seeds ({_sampler_name(preset, cfg)}) ...", flush=True)
        t_eval = time.time()
        res = evaluate_method(env, _eval_policy(cfg, preset), params, preset, n_envs=n_envs,
                              key=jax.random.PRNGKey(args.eval_seed))
        res["eval_seconds"] = time.time() - t_eval
        save_eval(mdir / "eval.npz", res, **meta)
        results[method] = res
        print(f"  score {res['score'].mean():.3f}  success {res['success'].mean():.3f}  "
              f"(protocol: {res['protocol_score'].mean():.3f} / "
              f"{res['protocol_success'].mean():.3f})  [{res['eval_seconds']:.0f} s]",
              flush=True)

    table = Table(
        title=f"Push-T (MJX re-creation), {len(seeds)} seeds, preset {preset.name}",
        columns=[f"score ({n_envs} starts)", f"success ({n_envs} starts)",
                 f"score ({preset.n_protocol} protocol starts)",
                 f"success ({preset.n_protocol} protocol starts)", "paper Table 3"],
        note=("Our MJX Push-T and scripted-expert demos, not the original env and human demos; "
              "score = mean over episodes of max_t clip(coverage/0.95, 0, 1); success = coverage "
              "> 0.95 at some step; mean ± sample std over seeds. The paper column is the "
              "paper's reported number, a reference only."),
    )
    for method in methods:
        r = results[method]
        table.add(METHOD_NAMES[method], {
            f"score ({n_envs} starts)": r["score"],
            f"success ({n_envs} starts)": r["success"],
            f"score ({preset.n_protocol} protocol starts)": r["protocol_score"],
            f"success ({preset.n_protocol} protocol starts)": r["protocol_success"],
        })
    for method in methods:
        mean, std = PAPER[method]
        table.add_reference(METHOD_NAMES[method],
                            {"paper Table 3": Cell(mean=mean, std=std, n=3)})
    table.save(run_dir, "results")
    print(table.to_markdown())

    plots.plot_training_curves(curves, run_dir / "training_curves.png")
    plots.plot_histogram({METHOD_NAMES[m]: results[m]["max_coverage"] for m in methods},
                         run_dir / "coverage_histogram.png", xlabel="max coverage per episode")
    for method in methods:
        states = results[method]["states"]  # (seeds, n_record, T+1, 5): first seed's episodes
        first = jax.tree.map(lambda a: np.asarray(a)[0], states)
        episodes = list(range(min(preset.n_record, 4)))
        viz.write_strip(first, P.draw, run_dir / f"rollouts_{method}.png",
                           episodes=episodes, n_frames=8)
        viz.write_gif(first, P.draw, run_dir / f"rollout_{method}.gif", stride=3)

    per_seed = {m: {k: np.asarray(v).tolist() for k, v in results[m].items()
                    if k in ("score", "success", "protocol_score", "protocol_success",
                             "eval_seconds")} for m in methods}
    rundir.save_json(run_dir / "results_per_seed.json", {
        "preset": preset.name, "seeds": seeds, "n_envs": n_envs, "per_seed": per_seed,
        "dataset": {"episodes": len(dataset.episode_ends), "steps": int(dataset.obs.shape[0])},
        "run": rundir.run_info(t0),
    })
    rundir.save_status(run_dir, finished=True)
    rundir.finish(run_dir, t0=t0)
    return run_dir


def parser() -> argparse.ArgumentParser:
    """CLI flags (shared ones from experiments.cli)."""
    p = cli.ArgumentParser(
        prog="python -m experiments.pusht", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[cli.parent_parser(default_preset="quick", presets=list(PRESETS),
                                   methods=list(METHOD_NAMES))],
        epilog="presets: quick = 2-core CPU in about 10 minutes (DDIM-10 evaluation); paper = "
               "the paper's DP-T / DP-Wavelet on a GPU (DDPM-100, DP's); tiny = the test "
               "suite's smoke run. The sampling flags set how the evaluation samples; with "
               "--resume only the evaluation reruns when they change. " + cli.EPILOG,
    )
    cli.add_demo_flags(
        p, demos="expert", default_data="runs/pusht/demos/expert-<n>-seed<k>.npz",
        n_demos_help="expert demos to collect/use (default: the preset's)",
        eval_seed_help="seed of the evaluation starts",
        steps_help="training steps (default: the preset's)",
    )
    p.add_argument("--zarr", type=Path, default=None,
                   help="train on Diffusion Policy's pusht_cchi_v7_replay.zarr instead")
    cli.add_sampling_flags(p, sampler_default="the preset's; quick ddim-10, paper ddpm-100, DP's")
    cli.retired_flags(p, {"--eval-sampler": "now --sampler", "--eval-dtype": "now --dtype",
                          "--eval-gelu": "now --gelu"})
    return p


def check_args(args: argparse.Namespace) -> PushTPreset:
    """The preset the flags ask for, and every evaluated method's config built from it, so
    that a bad combination is a `cli.UsageError` before any training."""
    preset = preset_from_args(args)
    for method in args.methods or [m for m, _ in preset.policies]:
        with cli.user_errors(cli.given_sampling_flags(args)):
            eval_config(preset.policy_config(method), preset)
    if args.zarr is not None and args.data is not None:
        raise cli.UsageError("--zarr and --data both name the demos; pass one of them")
    return preset


def main(argv: list[str] | None = None) -> None:
    """Entry point of `python -m experiments.pusht`: a user error (bad flag or file) is one
    line and exit status 2."""
    p = parser()
    args = p.parse_args(argv)

    def go() -> None:
        preset = check_args(args)
        if args.command == "collect":
            n = args.n_demos or preset.n_demos
            cli.collect_command(args.data, f"pusht_expert_{n}.npz", lambda path: load_or_collect(
                path, n, seed=args.data_seed, batch=preset.expert_batch))
            return
        run(args)

    cli.user_errors_exit(p.prog, go)


if __name__ == "__main__":
    main(sys.argv[1:])
