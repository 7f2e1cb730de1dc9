"""fit's reliability: fingerprints, self-verifying checkpoints, locks, load, curves, logs.

A 1-D point policy is trained on a reach-the-target expert and evaluated during training on
a tiny env. Fits share compiled trainers (`shared_trainers`): each Trainer compiles its
programs once, so one per (policy, config, dataset) keeps these tests cheap.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from wpjax import checkpoint, data, errors, evaluate, fingerprint, logs, runlock, train
from wpjax.algos.base import Policy


def tree_close(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


class PointEnv(Env):
    """1-D point, target 1: x <- x + clip(a, -0.2, 0.2); reward 1 - |x-1|; success |x-1|<0.05."""

    max_steps = 12

    def reset(self, rng):
        x = jax.random.uniform(rng, (), minval=-1.0, maxval=0.5)
        info = {"success": jnp.array(False)}
        return State(None, jnp.array([x]), jnp.float32(0), jnp.float32(0), {}, info)

    def step(self, state, action):
        x = state.obs[0] + jnp.clip(action[0], -0.2, 0.2)
        dist = jnp.abs(x - 1.0)
        return state.replace(obs=jnp.array([x]), reward=1.0 - dist, done=jnp.float32(0),
                             info={"success": dist < 0.05})

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "toy"


def point_policy():
    model = nn.Sequential([nn.Dense(16), nn.tanh, nn.Dense(1)])

    def init(key, dataset):
        return {"net": model.init(key, jnp.zeros((1, 1))),
                "aux": {"nz": data.fit_normalizer(dataset.action)}}

    def loss(params, batch, *, key):
        noise = 0.01 * jax.random.normal(key, batch.obs[:, 0].shape)
        pred = model.apply(params["net"], batch.obs[:, 0] + noise)
        mse = jnp.mean((pred - params["aux"]["nz"].normalize(batch.action[:, 0])) ** 2)
        return mse, {"mse": mse}

    def act(params, obs_history, *, key):
        return params["aux"]["nz"].unnormalize(model.apply(params["net"], obs_history[-1:]))

    return Policy("point", init, loss, act, obs_horizon=1, action_horizon=1, window=2,
                  use_ema=True, config=None, pad_before=0, pad_after=1)


def point_dataset(n_ep=8, length=12, seed=0):
    rng = np.random.default_rng(seed)
    obs, act = [], []
    for _ in range(n_ep):
        x = rng.uniform(-1.0, 0.5)
        for _ in range(length):
            a = float(np.clip(0.8 * (1.0 - x), -0.2, 0.2))
            obs.append([x])
            act.append([a])
            x += a
    return data.EpisodeDataset.create(np.array(obs), np.array(act),
                                      np.arange(1, n_ep + 1) * length)


POLICY, DATA = point_policy(), point_dataset()
RCFG = train.TrainConfig(steps=40, batch_size=8, lr=3e-3, warmup=5, cosine=True, log_every=10,
                         ckpt_every=20, keep_last=2, keep_best=1, val_fraction=0.25)
SEEDS = [0, 1]
_TRAINERS: dict = {}
_ROLLOUT: dict = {}
_FINISHED: dict = {}


@pytest.fixture()
def shared_trainers(monkeypatch):
    real = train.make_train

    def cached(policy, config, dataset, val_dataset=None):
        key = (policy, config, fingerprint.dataset_digest(dataset)["sha256"],
               None if val_dataset is None else fingerprint.dataset_digest(val_dataset)["sha256"])
        if key not in _TRAINERS:
            _TRAINERS[key] = real(policy, config, dataset, val_dataset)
        return _TRAINERS[key]

    monkeypatch.setattr(train, "make_train", cached)


def evaluate_points(step, params):
    """One compiled rollout program (16 envs x 2 seeds), reused at every call."""
    if "run" not in _ROLLOUT:
        _ROLLOUT["run"] = evaluate.make_rollout(PointEnv(), POLICY, n_envs=16, n_seeds=2)
    rec = _ROLLOUT["run"](params, jax.random.PRNGKey(7))
    return {"max_reward": rec.max_reward.mean(axis=-1), "final_reward": rec.final_reward,
            "success": rec.success.mean(axis=-1)}


def fit_point(run_dir, config=RCFG, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("evaluate_every", 20)
    kw.setdefault("evaluate_fn", evaluate_points)
    return train.fit(POLICY, config, DATA, seeds=SEEDS, run_dir=run_dir, **kw)


def rows_without_time(path):
    out = []
    for r in (json.loads(s) for s in open(path)):
        out.append({k: v for k, v in r.items() if k not in ("time", "eval_seconds")})
    return out


@pytest.fixture()
def finished(tmp_path_factory, shared_trainers):
    """A finished point run (checkpoints 20 and 40, curves at 20 and 40), made once."""
    if not _FINISHED:
        d = tmp_path_factory.mktemp("finished") / "run"
        res = fit_point(d)
        assert "wandb" not in sys.modules  # never imported unless asked
        _FINISHED.update(run=d, result=res)
    return _FINISHED["run"], _FINISHED["result"]


def copy_run(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_finished_run_outputs(finished):
    d, res = finished
    assert res.finished and res.step == 40 and res.best_key == "val_loss"
    assert checkpoint.CheckpointStore(d / "ckpt").steps() == [20, 40]
    rows = [json.loads(s) for s in open(d / "metrics.jsonl")]
    assert [r["step"] for r in rows] == [10, 20, 30, 40]
    assert "val_loss" in rows[1] and "val_loss_per_seed" in rows[3] and "val_loss" not in rows[0]
    curves = [json.loads(s) for s in open(d / "curves.jsonl")]
    assert [c["step"] for c in curves] == [20, 40]
    assert np.shape(curves[0]["max_reward"]) == (2,)
    assert np.shape(curves[0]["final_reward"]) == (2, 16)
    doc = json.loads((d / "config.json").read_text())
    assert doc["train"]["lr"] == RCFG.lr and doc["seeds"] == SEEDS
    assert doc["digest"] == res.fingerprint.digest and doc["created_by"]["wpjax"]
    tb = logs.read_tensorboard_scalars(d / "tb")
    assert [s for s, _ in tb["train/loss"]] == [10, 20, 30, 40]
    np.testing.assert_allclose([v for _, v in tb["train/loss"]], [r["loss"] for r in rows],
                               rtol=1e-6)
    assert [s for s, _ in tb["eval/max_reward"]] == [20, 40]
    assert [s for s, _ in tb["train/loss/seed1"]] == [10, 20, 30, 40]
    assert not (d / runlock.LOCK_NAME).exists()


def test_recorded_curve_equals_an_evaluation_of_the_saved_params(finished):
    d, res = finished
    curves = {c["step"]: c for c in map(json.loads, open(d / "curves.jsonl"))}
    for step in (20, 40):
        loaded = train.load(d, step=step, policy=POLICY)
        again = evaluate_points(step, loaded.params)
        for k, v in again.items():
            np.testing.assert_array_equal(np.asarray(v, np.float64), curves[step][k])
    tree_close(res.trainer.eval_params(res.states), train.load(d, policy=POLICY).params)


def test_other_settings_on_a_run_dir_are_refused_and_config_json_kept(finished, tmp_path):
    """It used to return the old model ("finished") and rewrite config.json."""
    d = copy_run(finished[0], tmp_path / "run")
    before = (d / "config.json").read_bytes()
    with pytest.raises(errors.FingerprintMismatch) as e:
        fit_point(d, dataclasses.replace(RCFG, lr=1e-3))
    msg = str(e.value)
    assert "train.lr: 0.003 in the checkpoint, 0.001 asked" in msg and "\n" not in msg
    assert "restart=True" in msg and "new run_dir" in msg
    assert [x.path for x in e.value.differences] == ["train.lr"]
    obs = np.array(DATA.obs)
    obs[3, 0] += 0.5
    with pytest.raises(errors.FingerprintMismatch, match="dataset.sha256"):
        train.fit(POLICY, RCFG, dataclasses.replace(DATA, obs=obs), seeds=SEEDS, run_dir=d,
                  progress=False)
    with pytest.raises(errors.FingerprintMismatch, match=r"seeds: \[0, 1\] in the checkpoint"):
        train.fit(POLICY, RCFG, DATA, seeds=[0, 2], run_dir=d, progress=False)
    with pytest.raises(errors.FingerprintMismatch, match="train.val_fraction"):
        fit_point(d, dataclasses.replace(RCFG, val_fraction=0.5))
    assert (d / "config.json").read_bytes() == before
    # the same settings: the finished result, no training
    again = fit_point(d)
    assert again.finished and again.first_chunk_seconds is None
    tree_close(again.states.params, finished[1].states.params)


@pytest.mark.parametrize("how", ["truncate", "flip", "garbage"])
def test_damaged_latest_checkpoint_falls_back_and_resumes_exactly(finished, tmp_path, how):
    """A damaged step 40 used to give a 147-line orbax traceback (truncated, garbage) or load
    silently (flipped bytes); now it is set aside and step 40 is trained again from 20."""
    d = copy_run(finished[0], tmp_path / "run")
    state = d / "ckpt" / "40" / "state"
    files = [os.path.join(r, f) for r, _, fs in os.walk(state) for f in fs]
    big = max(files, key=os.path.getsize)
    raw = bytearray(open(big, "rb").read())
    if how == "truncate":
        raw = raw[: len(raw) // 2]
    elif how == "flip":
        mid = len(raw) // 2
        raw[mid:mid + 64] = bytes(b ^ 0xFF for b in raw[mid:mid + 64])
    else:
        raw = bytearray(np.random.default_rng(0).bytes(len(raw)))
    open(big, "wb").write(bytes(raw))
    with pytest.warns(checkpoint.CheckpointWarning, match="40 is damaged") as w:
        res = fit_point(d)
    assert len(w) == 1 and "\n" not in str(w[0].message)
    assert res.finished and res.first_chunk_seconds > 0  # this call trained 30 and 40
    ref = finished[1].states
    tree_close(ref.params, res.states.params)
    tree_close(ref.ema_params, res.states.ema_params)
    tree_close(ref.opt_state, res.states.opt_state)
    assert (d / "ckpt" / "40.corrupt").is_dir()
    assert checkpoint.CheckpointStore(d / "ckpt").steps() == [20, 40]
    src = finished[0]
    assert rows_without_time(d / "metrics.jsonl") == rows_without_time(src / "metrics.jsonl")
    assert rows_without_time(d / "curves.jsonl") == rows_without_time(src / "curves.jsonl")
    tb = logs.read_tensorboard_scalars(d / "tb")
    assert [s for s, _ in tb["train/loss"]] == [10, 20, 30, 40]  # rebuilt: no duplicates
    assert [s for s, _ in tb["eval/success"]] == [20, 40]


class Killed(BaseException):
    """Stands for the process dying at that point (no cleanup of the checkpoint code runs)."""


@pytest.mark.parametrize("when", ["inside_orbax_save", "before_commit", "after_commit",
                                  "last_step_deleted"])
def test_kill_at_any_point_of_a_save_resumes_exactly(finished, tmp_path, monkeypatch, when):
    """The last/best pair used to be saved without coordination: a kill after best/N but before
    last/N made the next resume fail with StepAlreadyExistsError and lost the metrics row of
    N. A step is now one committed unit with its rows; a kill anywhere leaves a resumable run."""
    d = tmp_path / "run"
    if when == "last_step_deleted":  # what a kill before the step-40 unit leaves
        copy_run(finished[0], d)
        shutil.rmtree(d / "ckpt" / "40")
    else:
        store_cls = checkpoint.CheckpointStore
        real_write, real_commit = store_cls._write, store_cls._commit

        def write(self, target, state, meta):
            if target.endswith("/40") and when == "inside_orbax_save":
                real_write(self, target + ".orbax-checkpoint-tmp-1", state, meta)
                raise Killed
            real_write(self, target, state, meta)
            if target.endswith("/40") and when == "before_commit":
                raise Killed

        real_append = logs.append_jsonl

        def append(path, row):  # the metrics row of step 40 comes after its checkpoint
            if when == "after_commit" and row["step"] == 40:
                raise Killed
            real_append(path, row)

        with monkeypatch.context() as m:
            m.setattr(store_cls, "_write", write)
            m.setattr(store_cls, "_commit", real_commit)
            m.setattr(logs, "append_jsonl", append)
            with pytest.raises(Killed):
                fit_point(d)
    res = fit_point(d)
    assert res.finished and res.step == 40
    tree_close(finished[1].states.params, res.states.params)
    tree_close(finished[1].states.opt_state, res.states.opt_state)
    src = finished[0]
    assert rows_without_time(d / "metrics.jsonl") == rows_without_time(src / "metrics.jsonl")
    assert rows_without_time(d / "curves.jsonl") == rows_without_time(src / "curves.jsonl")
    assert sorted(os.listdir(d / "ckpt")) == ["20", "40"]


def test_old_checkpoint_layout_is_refused(tmp_path):
    (tmp_path / "ckpt" / "best" / "40").mkdir(parents=True)  # last/40 never written
    with pytest.raises(errors.RunDirError, match="older wpjax.*restart=True"):
        train.fit(POLICY, RCFG, DATA, seeds=SEEDS, run_dir=tmp_path, progress=False)


def test_a_second_fit_on_a_locked_run_dir_fails_at_once(tmp_path):
    code = ("import sys; from wpjax.runlock import RunLock; l = RunLock(sys.argv[1]).acquire();"
            " print('held', flush=True); sys.stdin.read()")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    holder = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.monotonic()
        with pytest.raises(errors.RunDirLocked, match=f"pid {holder.pid}") as e:
            fit_point(tmp_path)
        assert time.monotonic() - t0 < 5.0 and "\n" not in str(e.value)
        assert not (tmp_path / "config.json").exists()
    finally:
        holder.communicate("")


def test_load_rebuilds_a_real_policy_from_its_config(tmp_path):
    """load(run_dir) without the policy: IBC rebuilt from config.json, EMA params, seed axis."""
    from wpjax.algos import ibc

    cfg = ibc.IBCConfig(width=8, n_negatives=4, n_inference_samples=8, n_iters=1)
    pol = ibc.make_policy(cfg)
    rng = np.random.default_rng(0)
    ds = data.EpisodeDataset.create(rng.normal(size=(60, 3)), rng.normal(size=(60, 2)),
                                    [30, 60])
    tcfg = train.TrainConfig(steps=4, batch_size=4, log_every=4, ckpt_every=4, ema=True,
                             val_batches=1)
    res = train.fit(pol, tcfg, ds, seeds=[3, 4], run_dir=tmp_path, progress=False)
    loaded = train.load(tmp_path, expect_fingerprint=res.fingerprint)
    assert loaded.policy.config == cfg and loaded.policy.name == pol.name
    assert loaded.train_config == tcfg and loaded.seeds == (3, 4) and loaded.step == 4
    assert loaded.finished and loaded.best_key == "train_loss_eval"
    tree_close(res.trainer.eval_params(res.states), loaded.params)
    tree_close(res.states.ema_params, loaded.params["net"])  # the EMA net, not the last one
    assert not np.allclose(jax.tree.leaves(res.states.params["net"])[0],
                           jax.tree.leaves(loaded.params["net"])[0])
    assert jax.tree.structure(loaded.params) == jax.tree.structure(res.states.params)
    assert jax.tree.leaves(loaded.params)[0].shape[0] == 2
    with pytest.raises(errors.FingerprintMismatch, match="fingerprint"):
        train.load(tmp_path, expect_fingerprint="0" * 64)
    with pytest.raises(errors.CheckpointError, match="no checkpoint of step 5"):
        train.load(tmp_path, step=5)


def test_load_needs_the_policy_when_its_config_is_not_saved(finished):
    with pytest.raises(errors.RunDirError, match="pass policy="):
        train.load(finished[0])
    with pytest.raises(errors.FingerprintMismatch, match="policy.name"):
        train.load(finished[0], policy=dataclasses.replace(POLICY, name="other"))
    best = train.load(finished[0], step="best", policy=POLICY)
    rows = {r["step"]: r for r in map(json.loads, open(finished[0] / "metrics.jsonl"))}
    assert best.step == min((20, 40), key=lambda s: (rows[s]["val_loss"], -s))
    assert best.selection_value == pytest.approx(rows[best.step]["val_loss"])
    with pytest.raises(errors.RunDirError, match="no config.json"):
        train.load(finished[0] / "ckpt")


class FakeWandb(types.ModuleType):
    def __init__(self):
        super().__init__("wandb")
        self.calls = []

    def init(self, **kw):
        self.calls.append(("init", kw))
        fake = self

        class Run:
            def log(self, row, step):
                fake.calls.append(("log", step, row))

            def finish(self):
                fake.calls.append(("finish",))

        return Run()


def test_training_loss_is_named_so_best_uses_it_and_wandb_logs(tmp_path, shared_trainers,
                                                              monkeypatch, capsys):
    """With val_fraction=0 the "val_loss" was the training loss: it is now train_loss_eval,
    and it drives "best"; wandb (asked by the environment) gets the same rows."""
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    monkeypatch.setenv("WPJAX_WANDB", "my-project")
    cfg = dataclasses.replace(RCFG, val_fraction=0.0, ckpt_every=10, keep_last=1, keep_best=1)
    res = fit_point(tmp_path, cfg, progress=True)
    assert res.best_key == "train_loss_eval" and res.first_chunk_seconds > 0
    rows = [json.loads(s) for s in open(tmp_path / "metrics.jsonl")]
    assert all("val_loss" not in r and "train_loss_eval" in r for r in rows)
    best = min((r["train_loss_eval"], -r["step"]) for r in rows)
    kept = checkpoint.CheckpointStore(tmp_path / "ckpt").steps()
    assert kept == sorted({40, -best[1]})
    assert "first chunk (compile + 10 steps) took" in capsys.readouterr().err
    init = fake.calls[0]
    assert init[0] == "init" and init[1]["project"] == "my-project"
    assert init[1]["id"] == json.loads((tmp_path / "config.json").read_text())["run_id"]
    logged = [c for c in fake.calls if c[0] == "log"]
    assert [c[1] for c in logged if "train/loss" in c[2]] == [10, 20, 30, 40]
    assert [c[1] for c in logged if "eval/max_reward" in c[2]] == [20, 40]
    assert fake.calls[-1] == ("finish",)


def test_a_time_budget_stop_leaves_a_usable_curve(tmp_path, shared_trainers, monkeypatch):
    clock = iter(range(0, 100_000, 100))
    fake_time = types.SimpleNamespace(monotonic=lambda: float(next(clock)),  # 100 s a look
                                      perf_counter=time.perf_counter, time=time.time)
    with monkeypatch.context() as m:  # budget: 2 looks and a chunk, not 3
        m.setattr(train, "time", fake_time)
        res = fit_point(tmp_path, max_seconds=250.0, safety_seconds=0.0)
    assert not res.finished and res.step == 20
    curves = [json.loads(s) for s in open(tmp_path / "curves.jsonl")]
    assert [c["step"] for c in curves] == [20]
    assert train.load(tmp_path, policy=POLICY).step == 20
    res = fit_point(tmp_path)
    assert [c["step"] for c in res.curves] == [20, 40]


def test_evaluate_fn_checks(shared_trainers):
    with pytest.raises(ValueError, match="go together"):
        train.fit(POLICY, RCFG, DATA, seeds=SEEDS, evaluate_every=10, progress=False)
    bad = lambda step, params: {"reward": np.zeros(3)}
    with pytest.raises(ValueError, match=r"\['reward'\] must have shape \(n_seeds=2,\)"):
        fit_point(None, evaluate_every=10, evaluate_fn=bad)
