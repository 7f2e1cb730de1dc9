import dataclasses
import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import checkpoint, data, errors, train
from wpjax.algos.base import Policy


def tiny_dataset(n_ep=4, length=12, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n_ep * length, 3)).astype(np.float32)
    act = (obs @ rng.normal(size=(3, 2))).astype(np.float32)
    return data.EpisodeDataset.create(obs, act, np.arange(1, n_ep + 1) * length)


def linear_policy(use_ema=False):
    model = nn.Sequential([nn.Dense(16), nn.LayerNorm(), nn.relu, nn.Dense(2)])

    def init(key, dataset):
        net = model.init(key, jnp.zeros((1, 3)))
        return {"net": net, "aux": {"nz": data.fit_normalizer(dataset.action)}}

    def loss(params, batch, *, key):
        noise = 0.01 * jax.random.normal(key, batch.obs.shape)
        pred = model.apply(params["net"], batch.obs + noise)
        target = params["aux"]["nz"].normalize(batch.action)
        mse = jnp.mean((pred - target) ** 2)
        return mse, {"mse": mse}

    def act(params, obs_history, *, key):
        return params["aux"]["nz"].unnormalize(model.apply(params["net"], obs_history[-1:]))

    return Policy("linear", init, loss, act, obs_horizon=1, action_horizon=1, window=2,
                  use_ema=use_ema, config=None, pad_before=0, pad_after=1)


CFG = train.TrainConfig(steps=40, batch_size=8, lr=3e-3, weight_decay=0.1, warmup=5,
                        cosine=True, log_every=10, ckpt_every=20, val_fraction=0.25)


def tree_close(a, b, atol=0.0):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)


def test_decay_mask_weights_only():
    pol = linear_policy()
    params = pol.init(jax.random.PRNGKey(0), tiny_dataset())
    mask = train.decay_mask(params["net"])
    flat = jax.tree_util.tree_flatten_with_path(mask)[0]
    names = {jax.tree_util.keystr(p): v for p, v in flat}
    assert any(v for k, v in names.items() if "kernel" in k)
    assert not any(v for k, v in names.items() if "bias" in k or "scale" in k)


def test_ema_decay_schedule():
    d = np.asarray(jax.vmap(train.ema_decay)(jnp.arange(5)))
    np.testing.assert_allclose(d[:2], 0.0)
    np.testing.assert_allclose(d[2:], 1 - (1 + np.arange(1, 4)) ** -0.75, rtol=1e-6)
    assert float(train.ema_decay(10**9)) == pytest.approx(0.9999)


def test_loss_falls_and_chunking_is_exact():
    tr = train.make_train(linear_policy(), CFG, tiny_dataset())
    s0 = tr.init_state(jax.random.PRNGKey(1))
    f = jax.jit(tr.train_chunk, static_argnums=1)
    a, m = f(s0, 40)
    b, _ = f(f(s0, 15)[0], 25)
    tree_close(a.params, b.params)
    assert float(m["loss"][-5:].mean()) < float(m["loss"][:5].mean())
    assert int(a.step) == 40


def test_vmapped_seeds_equal_single():
    tr = train.make_train(linear_policy(use_ema=True), CFG, tiny_dataset())
    keys = jnp.stack([jax.random.PRNGKey(s) for s in (0, 1, 2)])
    states = tr.init_states(keys)
    states, _ = tr.train_chunks(states, 20)
    f = jax.jit(tr.train_chunk, static_argnums=1)
    for i in range(3):
        single, _ = f(tr.init_state(keys[i]), 20)
        tree_close(train.seed_state(states, i).params, single.params, atol=1e-5)
        tree_close(train.seed_state(states, i).ema_params, single.ema_params, atol=1e-5)
    # seeds differ
    p = jax.tree.leaves(states.params["net"])[0]
    assert not np.allclose(p[0], p[1])


def test_jitted_train_chunks_is_the_program_train_chunks_runs():
    tr = train.make_train(linear_policy(use_ema=True), CFG, tiny_dataset())
    states = tr.init_states(jnp.stack([jax.random.PRNGKey(s) for s in (0, 1)]))
    program, arrays = tr.jitted_train_chunks()
    compiled = program.lower(states, arrays, 5).compile()  # what HLO tools read
    assert "HloModule" in compiled.as_text()
    a, ma = compiled(states, arrays)
    b, mb = tr.train_chunks(states, 5)
    tree_close(a.params, b.params, atol=0)  # the same program: bitwise equal
    np.testing.assert_array_equal(np.asarray(ma["loss"]), np.asarray(mb["loss"]))
    assert ma["loss"].shape == (2, 5) and int(a.step[0]) == 5


def test_fit_resume_equals_uninterrupted(tmp_path):
    pol, ds = linear_policy(use_ema=True), tiny_dataset()
    full = train.fit(pol, CFG, ds, seeds=[0, 1], run_dir=tmp_path / "a", progress=False)
    assert full.finished and full.step == 40
    r1 = train.fit(pol, CFG, ds, stop_at=20, seeds=[0, 1], run_dir=tmp_path / "b", progress=False)
    assert r1.step == 20
    # "new process": fresh policy / trainer objects, restore from disk
    r2 = train.fit(linear_policy(use_ema=True), CFG, ds, seeds=[0, 1], run_dir=tmp_path / "b",
                   progress=False)
    assert r2.finished and r2.step == 40
    tree_close(full.states.params, r2.states.params)
    tree_close(full.states.ema_params, r2.states.ema_params)
    tree_close(full.states.opt_state, r2.states.opt_state)
    lines = [json.loads(s) for s in open(tmp_path / "b" / "metrics.jsonl")]
    assert [r["step"] for r in lines] == [10, 20, 30, 40]
    assert "val_loss" in lines[1] and len(lines[0]["loss_per_seed"]) == 2
    assert checkpoint.CheckpointStore(tmp_path / "b" / "ckpt").steps() == [20, 40]


def test_fit_wall_clock_budget(tmp_path):
    pol, ds = linear_policy(), tiny_dataset()
    cfg = dataclasses.replace(CFG, log_every=5)
    r = train.fit(pol, cfg, ds, seeds=[0], run_dir=tmp_path, progress=False, max_seconds=0.0,
                  safety_seconds=0.0)
    assert not r.finished and r.step == 0
    r = train.fit(pol, cfg, ds, seeds=[0], run_dir=tmp_path, progress=True)
    assert r.finished
    full = train.fit(pol, cfg, ds, seeds=[0], run_dir=None, progress=False)
    tree_close(full.states.params, r.states.params)


def test_fit_without_resume_refuses_a_run_and_restart_replaces_it(tmp_path):
    """resume=False into a run directory that holds a run refuses (it used to delete the
    checkpoints at once); restart=True removes every output of the old run and starts afresh,
    leaving no stale checkpoint for a later resume."""
    pol, ds = linear_policy(), tiny_dataset()
    train.fit(pol, CFG, ds, seeds=[0], run_dir=tmp_path, progress=False)  # steps 20, 40
    before = (tmp_path / "config.json").read_bytes()
    cfg = dataclasses.replace(CFG, steps=20)
    with pytest.raises(errors.RunExists, match="restart=True"):
        train.fit(pol, cfg, ds, seeds=[0], run_dir=tmp_path, progress=False, resume=False)
    assert (tmp_path / "config.json").read_bytes() == before
    assert checkpoint.CheckpointStore(tmp_path / "ckpt").steps() == [20, 40]
    again = train.fit(pol, cfg, ds, seeds=[0], run_dir=tmp_path, progress=False, resume=False,
                      restart=True)
    assert again.finished and again.step == 20
    fresh = train.fit(pol, cfg, ds, seeds=[0], run_dir=None, progress=False)
    tree_close(fresh.states.params, again.states.params)
    resumed = train.fit(pol, cfg, ds, seeds=[0], run_dir=tmp_path, progress=False)
    assert resumed.step == 20  # the earlier run's step 40 is gone
    tree_close(fresh.states.params, resumed.states.params)
    assert [json.loads(s)["step"] for s in open(tmp_path / "metrics.jsonl")] == [10, 20]
    assert json.loads((tmp_path / "config.json").read_text())["train"]["steps"] == 20


def test_resume_seed_mismatch(tmp_path):
    pol, ds = linear_policy(), tiny_dataset()
    train.fit(pol, CFG, ds, seeds=[0], run_dir=tmp_path, progress=False, stop_at=10)
    with pytest.raises(ValueError, match="seeds"):
        train.fit(pol, CFG, ds, seeds=[1], run_dir=tmp_path, progress=False)


def test_epochs_to_steps_and_config_checks():
    assert train.epochs_to_steps(1000, 64, 50) == 50 * 16
    with pytest.raises(ValueError, match="optimizer"):
        train.TrainConfig(optimizer="sgd")
    dp = train.TrainConfig.dp_pusht()
    assert (dp.lr, dp.betas, dp.weight_decay, dp.warmup, dp.batch_size, dp.ema) == (
        1e-4, (0.9, 0.95), 0.1, 1000, 256, True)
    b = train.TrainConfig.bet_kitchen()
    assert (b.lr, b.weight_decay, b.grad_clip, b.batch_size) == (1e-4, 0.1, 1.0, 64)


def test_lr_schedule_warmup_cosine():
    cfg = train.TrainConfig(steps=110, lr=1.0, warmup=10, cosine=True)
    _, sched = train.make_optimizer(cfg)
    assert float(sched(0)) == 0.0 and float(sched(5)) == pytest.approx(0.5)
    assert float(sched(10)) == pytest.approx(1.0)
    assert float(sched(60)) == pytest.approx(0.5, abs=1e-6)
    assert float(sched(110)) == pytest.approx(0.0, abs=1e-6)
    ibc_cfg = train.TrainConfig.ibc(steps=1000)
    _, sched = train.make_optimizer(ibc_cfg)
    assert float(sched(250)) == pytest.approx(1e-3 * 0.99**2)
