"""Original Push-T env (PyPI gym-pusht, pymunk) throughput: CPU processes stepping a fixed policy.

    python -m experiments.bench.original_env                          # one process per core
    python -m experiments.bench.original_env --processes 1 2 --episodes 2   # quick check

Each process builds `gym.make("gym_pusht/PushT-v0", obs_type=...)` (300-step time limit,
success ends an episode), waits at a barrier, then runs `--episodes` episodes with the
policy: `random` (uniform targets in [0, 512]^2 from a seeded generator) or `heuristic`
(deterministic: go behind the T's centre on the far side from the goal, then push it
towards the goal; it sees only the observation). No rendering happens with the state or
keypoint observations; SDL's dummy video driver is set anyway. Reported: env steps/s and
episodes/s over all processes (total / slowest process's wall time), "episodes/s (300)" =
env steps/s / 300 (bench.eval's definition, comparable to the MJX table), and the mean
steps/s of one process. The policy's own cost is included (negligible for these policies).

`--samplers ddim-10 ddpm-100` adds rows with a diffusion policy in the loop, evaluated the
way Diffusion Policy evaluates on the original env: a gymnasium `AsyncVectorEnv` of
`--dp-envs` envs (one process each, state observations), whose states are turned into our
20-d keypoint observation, and one batched policy call (`harness.dp_policy`'s DP-T, or
DP-Wavelet with `--trunk dp-wavelet`, at the `--preset`'s size, jitted on JAX's default
device, the GPU where there is one) per `n_action_steps` (8) env steps, for `--dp-env-steps`
steps per env; the sampling flags (`--dtype`, `--gelu`, `--attn-impl`, ...) are those of
`bench.eval`. This is the same policy and the same per-call work as
`bench.eval`'s "with policy" column, so the two tables compare env + policy against env +
policy. Episodes end and reset inside the vector env as they come (the observation history
is not reset there; throughput does not depend on it). The policy's share of the wall time
is reported.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import json
import multiprocessing as mp
import os
import platform
import queue as queue_mod
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from experiments import cli, original_pusht

MAX_STEPS = original_pusht.MAX_STEPS
GOAL = np.array([256.0, 256.0])
PUSHT_HINT = original_pusht.HINT
make_env = original_pusht.make_env


def pusht_available() -> bool:
    """Whether gym_pusht can be found (without importing pygame)."""
    return importlib.util.find_spec("gym_pusht") is not None


def positions(obs: Any, obs_type: str) -> tuple[np.ndarray, np.ndarray]:
    """(agent xy, block centre xy) from an observation of `obs_type`."""
    if obs_type == "state":
        o = np.asarray(obs, dtype=np.float64)
        return o[:2], o[2:4]
    if obs_type == "environment_state_agent_pos":
        kp = np.asarray(obs["environment_state"], dtype=np.float64).reshape(-1, 2)
        return np.asarray(obs["agent_pos"], dtype=np.float64), kp.mean(axis=0)
    raise ValueError(f"obs_type must be state or environment_state_agent_pos, got {obs_type!r}")


def heuristic_action(obs: Any, obs_type: str, *, behind: float = 45.0,
                     reach: float = 12.0) -> np.ndarray:
    """Deterministic push-towards-goal: approach the point `behind` px past the block, then push."""
    agent, block = positions(obs, obs_type)
    d = GOAL - block
    n = float(np.linalg.norm(d))
    if n < 1.0:
        return block.astype(np.float32)
    u = d / n
    pre = block - behind * u
    target = pre if np.linalg.norm(agent - pre) > reach else block + 20.0 * u
    return np.clip(target, 0.0, 512.0).astype(np.float32)


def _worker(idx: int, cfg: dict, barrier: Any, out: Any) -> None:
    """Run cfg["episodes"] episodes after the barrier; put a result dict on `out`."""
    try:
        env = make_env(cfg["obs_type"])
        rng = np.random.default_rng(cfg["seed"] + 7919 * idx)
        policy = cfg["policy"]
        env.reset(seed=cfg["seed"] + 10_000 + idx)  # warm-up: imports, first space build
        env.step(np.array([256.0, 256.0], dtype=np.float32))
        barrier.wait(timeout=600)
        t0 = time.perf_counter()
        steps = successes = 0
        max_rewards = []
        for e in range(cfg["episodes"]):
            obs, _ = env.reset(seed=cfg["seed"] + 1000 * idx + e)
            best, done = 0.0, False
            while not done:
                if policy == "random":
                    a = rng.uniform(0.0, 512.0, size=2).astype(np.float32)
                else:
                    a = heuristic_action(obs, cfg["obs_type"])
                obs, r, term, trunc, info = env.step(a)
                steps += 1
                best = max(best, float(r))
                done = bool(term or trunc)
            successes += int(bool(info.get("is_success", False)))
            max_rewards.append(best)
        elapsed = time.perf_counter() - t0
        out.put({"idx": idx, "steps": steps, "episodes": cfg["episodes"], "successes": successes,
                 "elapsed": elapsed, "mean_max_reward": float(np.mean(max_rewards))})
    except BaseException as e:  # noqa: BLE001 - reported by the parent
        with contextlib.suppress(Exception):
            barrier.abort()
        out.put({"idx": idx, "error": f"{type(e).__name__}: {e}",
                 "traceback": traceback.format_exc()})


def run_one(policy: str, processes: int, args: argparse.Namespace) -> dict:
    """`processes` workers with `policy`; returns the aggregated row."""
    ctx = mp.get_context(args.start_method)
    barrier, out = ctx.Barrier(processes), ctx.Queue()
    cfg = {"obs_type": args.obs_type, "policy": policy, "episodes": args.episodes,
           "seed": args.seed}
    procs = [ctx.Process(target=_worker, args=(i, cfg, barrier, out), daemon=True)
             for i in range(processes)]
    for p in procs:
        p.start()
    results = []
    try:
        for _ in procs:
            results.append(out.get(timeout=args.timeout))
    except queue_mod.Empty:
        results.append({"idx": -1, "error": f"no result within --timeout {args.timeout} s"})
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    errors = [r for r in results if "error" in r]
    row: dict[str, Any] = {"policy": policy, "obs_type": args.obs_type, "processes": processes,
                           "episodes_per_process": args.episodes}
    if errors:
        row["error"] = errors[0]["error"]
        row["traceback"] = errors[0].get("traceback", "")
        return row
    wall = max(r["elapsed"] for r in results)
    steps = sum(r["steps"] for r in results)
    eps = sum(r["episodes"] for r in results)
    row.update(
        env_steps=steps, episodes=eps, wall_s=wall, env_steps_per_s=steps / wall,
        episodes_per_s=eps / wall, episodes_per_s_300=steps / wall / MAX_STEPS,
        steps_per_s_per_process=float(np.mean([r["steps"] / r["elapsed"] for r in results])),
        success_rate=sum(r["successes"] for r in results) / eps,
        mean_max_reward=float(np.mean([r["mean_max_reward"] for r in results])),
    )
    return row


def run_dp(policy: Any, params: Any, label: str, n_envs: int, args: argparse.Namespace) -> dict:
    """`policy` (`harness.dp_policy`'s DP-T) stepping an `AsyncVectorEnv` of `n_envs` original
    envs."""
    import gymnasium as gym
    import jax
    import jax.numpy as jnp

    from envs import pusht as P
    from experiments.bench.harness import device_label

    to, na = policy.obs_horizon, policy.action_horizon

    @jax.jit
    def act(params: Any, hist: jax.Array, key: jax.Array) -> jax.Array:  # (n, to, 5) -> (n, na, 2)
        obs = jax.vmap(jax.vmap(P.observation))(hist.astype(jnp.float32))
        keys = jax.random.split(key, hist.shape[0])
        return jax.vmap(lambda o, k: policy.act(params, o, key=k))(obs, keys)

    envs = gym.vector.AsyncVectorEnv([functools.partial(make_env, "state")] * n_envs,
                                     context=args.start_method)
    try:
        obs, _ = envs.reset(seed=args.seed)
        hist = np.repeat(np.asarray(obs)[:, None], to, axis=1)
        key = jax.random.PRNGKey(args.seed)
        rounds = max(1, -(-args.dp_env_steps // na))
        policy_s = env_s = 0.0
        for r in range(rounds + 1):  # round 0 compiles and warms up, untimed
            key, sub = jax.random.split(key)
            t0 = time.perf_counter()
            actions = np.asarray(act(params, hist, sub))
            t1 = time.perf_counter()
            for i in range(na):
                obs, *_ = envs.step(actions[:, i])
                hist = np.concatenate([hist[:, 1:], np.asarray(obs)[:, None]], axis=1)
            t2 = time.perf_counter()
            if r > 0:
                policy_s, env_s = policy_s + t1 - t0, env_s + t2 - t1
    finally:
        envs.close()
    wall, n_steps = policy_s + env_s, n_envs * na * rounds
    return {"policy": label,
            "obs_type": "state", "processes": n_envs, "policy_device": device_label(),
            "env_steps": n_steps,
            "wall_s": wall, "env_steps_per_s": n_steps / wall,
            "episodes_per_s_300": n_steps / wall / MAX_STEPS,
            "env_steps_per_s_env_only": n_steps / env_s, "policy_share": policy_s / wall}


def run(args: argparse.Namespace) -> dict:
    """Every (policy, processes) pair; returns {"host", "rows", ...}."""
    if not pusht_available():
        raise SystemExit(PUSHT_HINT)
    make_env(args.obs_type).close()  # fail early, in the parent, with the hint
    import gym_pusht
    import pymunk

    rows = []
    for policy in args.policies:
        for n in args.processes:
            row = run_one(policy, n, args)
            rows.append(row)
            if "error" in row:
                print(f"{policy:9s} {n:4d} processes FAILED: {row['error']}\n{row['traceback']}",
                      flush=True)
                continue
            print(f"{policy:9s} {n:4d} processes {row['env_steps_per_s']:10.0f} env steps/s "
                  f"{row['episodes_per_s']:8.2f} episodes/s ({row['steps_per_s_per_process']:.0f} "
                  f"steps/s per process, success {row['success_rate']:.2f})", flush=True)
    params = None
    for sampler, steps in args.samplers:
        # jax only for the DP rows: the env workers import this module without it
        from experiments.bench.harness import DP_TRUNKS, dp_policy_of_flags

        policy, params, options = dp_policy_of_flags(args, params, sampler=sampler,
                                                     denoising_steps=steps)
        name = DP_TRUNKS[args.trunk][0]
        label = f"{name} {args.preset} {sampler}-{steps}"
        if options.words():
            label += f" ({', '.join(options.words())})"
        for n in args.dp_envs:
            row = run_dp(policy, params, label, n, args)
            rows.append(row)
            print(f"{row['policy']} {n:4d} envs {row['env_steps_per_s']:10.0f} env steps/s "
                  f"({row['episodes_per_s_300']:.2f} episodes/s; policy "
                  f"{100 * row['policy_share']:.0f}% of wall)", flush=True)
    return {"host": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
            "gym_pusht": getattr(gym_pusht, "__version__", _dist_version("gym-pusht")),
            "pymunk": pymunk.version, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "rows": rows}


def _dist_version(name: str) -> str:
    try:
        from importlib.metadata import version
        return version(name)
    except Exception:  # noqa: BLE001
        return "unknown"


def to_markdown(result: dict) -> str:
    """Markdown table of `run`'s rows."""
    lines = [f"Host {result['host']}; gym-pusht {result['gym_pusht']}, pymunk {result['pymunk']}"]
    dp = [r for r in result["rows"] if "policy_share" in r]
    fixed = [r for r in result["rows"] if "policy_share" not in r]
    if fixed:
        lines += ["", "| policy | obs | processes | episodes | env steps/s | episodes/s |"
                  " episodes/s (300) | steps/s per process | success |",
                  "|---|---|---|---|---|---|---|---|---|"]
    for r in fixed:
        if "error" in r:
            lines.append(f"| {r['policy']} | {r['obs_type']} | {r['processes']} | - | failed: "
                         f"{r['error'][:60].replace('|', '/')} | - | - | - | - |")
            continue
        lines.append(f"| {r['policy']} | {r['obs_type']} | {r['processes']} | {r['episodes']} | "
                     f"{r['env_steps_per_s']:.4g} | {r['episodes_per_s']:.3g} | "
                     f"{r['episodes_per_s_300']:.3g} | {r['steps_per_s_per_process']:.4g} | "
                     f"{r['success_rate']:.2f} |")
    if dp:
        lines += ["", "With a diffusion policy in the loop (AsyncVectorEnv, one process per env):",
                  "", "| policy | policy device | envs | env steps/s | episodes/s (300) |"
                  " env steps/s (env time only) | policy share of wall |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['policy']} | {r['policy_device']} | {r['processes']} | "
                  f"{r['env_steps_per_s']:.4g} | {r['episodes_per_s_300']:.3g} | "
                  f"{r['env_steps_per_s_env_only']:.4g} | {100 * r['policy_share']:.0f}% |"
                  for r in dp]
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.original_env",
                           description=__doc__, epilog=cli.EPILOG,
                           formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--processes", type=cli.positive_int, nargs="+", default=[os.cpu_count() or 1],
                   help=f"worker process counts to measure (default: cores = {os.cpu_count()})")
    p.add_argument("--episodes", type=cli.positive_int, default=10,
                   help="episodes per process (default 10; each up to 300 steps)")
    p.add_argument("--policies", nargs="*", choices=["random", "heuristic"],
                   default=["random", "heuristic"],
                   help="fixed policies (default: both; `--policies` alone: none)")
    p.add_argument("--dp-envs", type=cli.positive_int, nargs="+", default=[os.cpu_count() or 1],
                   dest="dp_envs", help="envs (= processes) of the DP rows (default: cores)")
    p.add_argument("--dp-env-steps", type=cli.positive_int, default=96, dest="dp_env_steps",
                   help="timed control steps per env of the DP rows (after one warm-up call; "
                        "default 96)")
    cli.bench_preset_flag(p, "DP policy of the DP rows")
    cli.trunk_flag(p)
    # --samplers: the DP rows, one per sampler (none by default: fixed policies only)
    cli.add_sampling_flags(p, samplers=[], retired_prefix="--dp-")
    cli.retired_flags(p, {"--dp-quick": "now --preset quick", "--dp-trunk": "now --trunk",
                          "--dp-steps": "now --dp-env-steps"})
    p.add_argument("--obs-type", default="environment_state_agent_pos", dest="obs_type",
                   choices=["environment_state_agent_pos", "state"],
                   help="gym-pusht obs_type (default: T keypoints + agent, the low-dim input)")
    p.add_argument("--seed", type=cli.nonneg_int, default=0,
                   help="base seed of resets and random actions (default 0)")
    p.add_argument("--start-method", default="spawn", dest="start_method",
                   choices=["spawn", "forkserver", "fork"], help="multiprocessing start method")
    p.add_argument("--timeout", type=cli.positive_float, default=1800.0,
                   help="seconds to wait for each worker's result (default 1800)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for bench_pusht_original.{md,json}")
    return p


def main(argv: list[str] | None = None) -> None:
    """Run and print (optionally save) the table."""
    cli.user_errors_exit("python -m experiments.bench.original_env", lambda: _main(argv))


def _main(argv: list[str] | None) -> None:
    args = parser().parse_args(argv)
    original_pusht.quiet_env()
    result = run(args)
    table = to_markdown(result)
    print(table)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_pusht_original.md").write_text(table + "\n")
        (args.out / "bench_pusht_original.json").write_text(json.dumps(result, indent=2))
    if any("error" in r for r in result["rows"]):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
