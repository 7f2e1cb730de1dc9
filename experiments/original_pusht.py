"""The original Push-T (PyPI gym-pusht, pymunk) as a policy evaluation: CPU worker processes
step the envs, the policy runs batched on JAX's default device (the GPU where there is one).

    from experiments import original_pusht
    if original_pusht.unavailable() is None:
        res = original_pusht.evaluate(policy, params, starts, key=key, processes=16)
        res["max_reward"], res["success"]          # (n_seeds, n_starts) each

This is Diffusion Policy's evaluation on the original env: every env starts from a given
5-d state (agent x, y, block x, y, angle; set with gym-pusht's `reset_to_state`, which keeps
the original's legacy placement), the policy sees the last `policy.obs_horizon` observations
(the first one repeated at the start, as DP's `MultiStepWrapper`) turned into our 20-d
keypoint observation (`envs.pusht.observation`: the same function the MJX env uses), and
each call's first `policy.action_horizon` actions are executed one by one until the episode
ends: on success (gym-pusht terminates when coverage > 0.95) or after 300 steps. A rollout's
score is its best reward, `clip(coverage / 0.95, 0, 1)`, and its success whether it reached
coverage > 0.95: the metrics of `experiments.pusht` on the MJX env.

All seeds' envs are stepped together: one policy call per round for the (n_seeds, n_starts)
batch (params with a leading seed axis, vmapped), then every worker steps its share of the
envs. gym-pusht imports pygame and cv2 at import time, so it needs gymnasium, pymunk (and
cffi), shapely, pygame and opencv-python (or opencv-python-headless, which also provides cv2)
and numpy; `WHEELS` lists them. Workers are spawned processes that import
this module, which imports neither JAX nor MuJoCo at module level.
"""

from __future__ import annotations

import contextlib
import importlib.util
import multiprocessing as mp
import os
import traceback
from collections.abc import Sequence
from typing import Any

import numpy as np

ENV_ID = "gym_pusht/PushT-v0"
MAX_STEPS = 300
WHEELS = ("gym-pusht", "gymnasium", "farama-notifications", "typing-extensions", "pymunk",
          "cffi", "shapely", "pygame", "opencv-python")
"""What `import gym_pusht` and stepping its env import besides numpy (checked with
sys.modules): opencv-python-headless can stand in for opencv-python (both provide cv2);
pip's resolver also asks for cloudpickle (gymnasium) and pycparser (cffi), which are not
imported here (`pip install --no-deps` can leave them out)."""
HINT = (
    "gym-pusht is not importable. Install it (not a wpjax dependency): `pip install gym-pusht` "
    f"(it pulls {', '.join(WHEELS[1:])}); where pip cannot reach the internet, install "
    "those wheels from a folder (`pip install --no-index --find-links DIR gym-pusht`)"
)


def quiet_env() -> None:
    """No window and no pygame banner: SDL's dummy video driver (nothing is rendered)."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def unavailable() -> str | None:
    """None when gym-pusht can be imported here, else the reason and how to install it."""
    if importlib.util.find_spec("gym_pusht") is None:
        return HINT
    quiet_env()
    try:
        import gym_pusht  # noqa: F401
    except ImportError as e:
        return f"{HINT} ({type(e).__name__}: {e})"
    return None


def versions() -> dict[str, str]:
    """Versions of gym-pusht and pymunk (part of what determines an evaluation)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("gym-pusht", "pymunk"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "missing"
    return out


def make_env(obs_type: str = "state") -> Any:
    """The registered gym-pusht env with its wrappers (TimeLimit 300 etc.)."""
    quiet_env()
    try:
        import gym_pusht  # noqa: F401  (registers the env id)
        import gymnasium as gym
    except ImportError as e:
        raise ImportError(f"{HINT} ({e})") from e
    return gym.make(ENV_ID, obs_type=obs_type)


# ----------------------------------------------------------------------------- workers


def _worker(conn: Any, starts: np.ndarray, max_steps: int) -> None:
    """Own one env per start; answer 'step' messages until 'close'.

    Replies: after start-up the (n, 5) reset observations; to ('step', actions (n, Ha, 2))
    a dict of per-env arrays: executed (n,) steps this round, obs (n, Ha, 5) the states
    after each executed step (rows past `executed` are undefined), best reward (n,),
    success (n,), done (n,), length (n,).
    """
    try:
        envs = [make_env("state") for _ in range(len(starts))]
        obs0 = np.stack([np.asarray(e.reset(options={"reset_to_state": np.asarray(s, np.float64)}
                                            )[0], np.float64) for e, s in zip(envs, starts)])
        n = len(envs)
        best = np.zeros(n)
        success = np.zeros(n, bool)
        done = np.zeros(n, bool)
        length = np.zeros(n, np.int64)
        conn.send(("ok", obs0))
        while True:
            msg, actions = conn.recv()
            if msg == "close":
                break
            ha = actions.shape[1]
            obs = np.zeros((n, ha, 5))
            executed = np.zeros(n, np.int64)
            for i, env in enumerate(envs):
                for t in range(ha):
                    if done[i]:
                        break
                    o, r, term, trunc, info = env.step(np.asarray(actions[i, t], np.float32))
                    obs[i, t] = o
                    executed[i] += 1
                    length[i] += 1
                    best[i] = max(best[i], float(r))
                    success[i] |= bool(info.get("is_success", False))
                    done[i] = bool(term or trunc) or length[i] >= max_steps
            conn.send(("ok", {"executed": executed, "obs": obs, "best": best.copy(),
                              "success": success.copy(), "done": done.copy(),
                              "length": length.copy()}))
        for env in envs:
            env.close()
    except BaseException as e:  # noqa: BLE001 - reported by the parent
        with contextlib.suppress(Exception):
            conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        conn.close()


def _recv(conn: Any, timeout: float) -> Any:
    if not conn.poll(timeout):
        raise TimeoutError(f"an original-env worker sent nothing within {timeout:.0f} s")
    kind, value = conn.recv()
    if kind == "error":
        raise RuntimeError(f"an original-env worker failed: {value}")
    return value


# ----------------------------------------------------------------------------- evaluation


def evaluate(
    policy: Any,
    params: Any,
    starts: Any,
    *,
    key: Any,
    processes: int | None = None,
    max_steps: int = MAX_STEPS,
    start_method: str = "spawn",
    timeout: float = 600.0,
) -> dict[str, np.ndarray]:
    """Roll out `policy` with seed-stacked `params` from each of `starts` on the original env.

    policy: a wpjax Policy (unbatched `act(params, obs (obs_horizon, 20)) -> (>= Ha, 2)`);
    params: pytree with a leading seed axis (n_seeds, ...); starts: (n_starts, 5) original
    states (every seed rolls out from every start); key: the policy's sampling key (round r
    uses fold_in(key, r), split over seeds, then over envs); processes: CPU workers (default:
    the cores, at most one per env). Same key, same numbers (on one machine).

    Returns {'max_reward', 'success', 'length'}: (n_seeds, n_starts) float64 / float64 (0/1) /
    int64, and 'score', 'success_rate': (n_seeds,) means.
    """
    import jax
    import jax.numpy as jnp

    from envs import pusht as P

    starts = np.asarray(starts, np.float64)
    if starts.ndim != 2 or starts.shape[1] != 5 or starts.shape[0] < 1:
        raise ValueError(f"starts must have shape (n_starts, 5) = (agent x, y, block x, y, "
                         f"angle), got {starts.shape}")
    leaves = jax.tree.leaves(params)
    if not leaves or any(np.ndim(x) < 1 for x in leaves):
        raise ValueError("params must be a pytree of arrays with a leading seed axis")
    n_seeds = int(leaves[0].shape[0])
    if any(x.shape[0] != n_seeds for x in leaves):
        raise ValueError("params leaves must share the leading seed axis")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    why = unavailable()
    if why is not None:
        raise ImportError(why)
    to, ha = int(policy.obs_horizon), int(policy.action_horizon)
    n_starts = starts.shape[0]
    n_envs = n_seeds * n_starts
    procs = max(1, min(int(processes or os.cpu_count() or 1), n_envs))
    env_starts = np.tile(starts, (n_seeds, 1))  # env j = seed j // n_starts, start j % n_starts
    shares = np.array_split(np.arange(n_envs), procs)

    @jax.jit
    def act(params: Any, hist: jax.Array, k: jax.Array) -> jax.Array:
        """(n_seeds, n_starts, To, 5) states -> (n_seeds, n_starts, Ha, 2) actions."""
        obs = jax.vmap(jax.vmap(jax.vmap(P.observation)))(hist.astype(jnp.float32))

        def one_seed(p, o, ks):
            keys = jax.random.split(ks, n_starts)
            return jax.vmap(lambda oi, ki: policy.act(p, oi, key=ki)[:ha])(o, keys)

        return jax.vmap(one_seed)(params, obs, jax.random.split(k, n_seeds))

    quiet_env()
    ctx = mp.get_context(start_method)
    pipes, workers = [], []
    try:
        for share in shares:
            parent, child = ctx.Pipe()
            w = ctx.Process(target=_worker, args=(child, env_starts[share], max_steps),
                            daemon=True)
            w.start()
            child.close()
            pipes.append(parent)
            workers.append(w)
        obs0 = np.concatenate([_recv(c, timeout) for c in pipes])  # (n_envs, 5)
        hist = np.repeat(obs0[:, None], to, axis=1)  # (n_envs, To, 5)
        done = np.zeros(n_envs, bool)
        best = np.zeros(n_envs)
        success = np.zeros(n_envs, bool)
        length = np.zeros(n_envs, np.int64)
        rounds = -(-max_steps // ha)
        for r in range(rounds):
            if done.all():
                break
            k = jax.random.fold_in(key, r)
            acts = np.asarray(jax.device_get(act(params, jnp.asarray(
                hist.reshape(n_seeds, n_starts, to, 5)), k)), np.float64)
            acts = acts.reshape(n_envs, ha, 2)
            for c, share in zip(pipes, shares):
                c.send(("step", acts[share]))
            for c, share in zip(pipes, shares):
                out = _recv(c, timeout)
                for j, e in enumerate(share):
                    n_ex = int(out["executed"][j])
                    if n_ex:
                        hist[e] = np.concatenate([hist[e], out["obs"][j, :n_ex]])[-to:]
                best[share], success[share] = out["best"], out["success"]
                done[share], length[share] = out["done"], out["length"]
        for c in pipes:
            with contextlib.suppress(OSError):
                c.send(("close", None))
    finally:
        for w in workers:
            w.join(timeout=10)
            if w.is_alive():
                w.terminate()
        for c in pipes:
            c.close()
    shape = (n_seeds, n_starts)
    max_reward = best.reshape(shape)
    succ = success.reshape(shape).astype(np.float64)
    return {"max_reward": max_reward, "success": succ, "length": length.reshape(shape),
            "score": max_reward.mean(axis=1), "success_rate": succ.mean(axis=1)}


def protocol_starts(seeds: Sequence[int]) -> np.ndarray:
    """(len(seeds), 5) float64: the starts Diffusion Policy's PushTEnv draws for `seeds`
    (its evaluation's test seeds are 100000..100049), as `envs.pusht.original_seed_state`."""
    from envs import pusht as P

    return np.stack([np.asarray(P.original_seed_state(int(s)), np.float64) for s in seeds])
