"""wpjax.sharding and experiments.sweep: padding helpers in-process; sharded == unsharded on 4
fake CPU devices; the sweep trains through wpjax.train.drive (run directories, resume)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep
from wpjax import checkpoint, errors, runlock, sharding, train

ROOT = Path(__file__).resolve().parents[1]


def test_pad_unpad_and_mesh_one_device():
    tree = {"a": np.arange(6.0).reshape(3, 2), "b": jnp.arange(3)}
    padded, n = sharding.pad_leading(tree, 4)
    assert n == 3 and padded["a"].shape == (4, 2) and padded["b"].shape == (4,)
    np.testing.assert_array_equal(padded["a"][3], tree["a"][2])  # edge-padded
    back = sharding.unpad_leading(padded, n)
    np.testing.assert_array_equal(back["a"], tree["a"])
    assert sharding.padded_size(5, 4) == 8 and sharding.padded_size(8, 4) == 8
    mesh = sharding.make_mesh({"sweep": -1})
    assert mesh.shape["sweep"] == len(jax.devices())
    with pytest.raises(ValueError, match="leading"):
        sharding.pad_leading({"a": np.zeros(3), "b": np.zeros(2)}, 2)
    out = sharding.sweep_map(lambda p, x: p * x, jnp.arange(3.0), 2.0, mesh=mesh)
    np.testing.assert_allclose(out, [0.0, 2.0, 4.0])
    assert sharding.init_distributed() is False


SCRIPT = textwrap.dedent(
    """
    import sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_numpy_dtype_promotion", "standard")
    sys.path.insert(0, "tests")
    from wpjax import sharding, evaluate
    from test_evaluate import PointEnv, GainPolicy
    assert len(jax.devices()) == 4, jax.devices()

    # 1) a tiny training loop over a sweep of (seed, lr): 6 points padded to 8 on 4 devices
    def train(hp, data):
        x, y = data
        w = jax.random.normal(jax.random.key(hp["seed"]), (3,))
        def step(w, _):
            g = jax.grad(lambda w: jnp.mean((x @ w - y) ** 2))(w)
            return w - hp["lr"] * g, jnp.mean((x @ w - y) ** 2)
        w, losses = jax.lax.scan(step, w, None, length=25)
        return {"w": w, "loss": losses}
    x = jax.random.normal(jax.random.key(0), (32, 3))
    y = x @ jnp.array([1.0, -2.0, 0.5])
    hp = {"seed": jnp.array([0, 1, 2, 0, 1, 2]), "lr": jnp.array([0.01] * 3 + [0.1] * 3)}
    ref = jax.vmap(train, in_axes=(0, None))(hp, (x, y))
    for mesh in (sharding.make_mesh({"sweep": 4}),
                 sharding.make_mesh({"sweep": 2, "env": 2})):
        out = sharding.sweep_map(train, hp, (x, y), mesh=mesh)
        assert out["w"].shape == (6, 3)
        np.testing.assert_allclose(out["w"], ref["w"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out["loss"], ref["loss"], rtol=1e-5, atol=1e-6)
    shapes = sharding.sweep_shapes(train, hp, (x, y), mesh=mesh)  # traced only (2x2 mesh)
    assert shapes["w"].shape == (6, 3) and shapes["loss"].dtype == out["loss"].dtype
    want = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("sweep"))
    assert shapes["w"].sharding == want, shapes["w"].sharding
    try:
        sharding.sweep_shapes(train, hp, (x, y), mesh=sharding.make_mesh({"sweep": 4}))
        raise AssertionError("expected ValueError")
    except ValueError as e:
        assert "multiple of mesh['sweep'] = 4" in str(e)

    # 2) rollouts: env axis sharded (1-D mesh) and seed x env sharded (2-D mesh)
    env, pol = PointEnv(), GainPolicy()
    key = jax.random.key(5)
    p1 = {"gain": jnp.float32(0.5), "noise": jnp.float32(0.05)}
    r0 = evaluate.rollout(env, pol, p1, n_envs=8, key=key, info_keys=("dist",))
    m1 = sharding.make_mesh({"env": 4})
    r1 = evaluate.rollout(env, pol, p1, n_envs=8, key=key, info_keys=("dist",), mesh=m1)
    assert len(r1.max_reward.sharding.device_set) == 4, r1.max_reward.sharding
    np.testing.assert_allclose(r1.max_reward, r0.max_reward, rtol=1e-6)
    np.testing.assert_allclose(r1.traces["dist"], r0.traces["dist"], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(r1.length, r0.length)
    ps = {"gain": jnp.array([0.2, 0.5]), "noise": jnp.array([0.05, 0.05])}
    rs0 = evaluate.rollout_seeds(env, pol, ps, n_envs=8, key=key)
    m2 = sharding.sweep_env_mesh(2)
    assert dict(m2.shape) == {"sweep": 2, "env": 2}
    ps_sh = sharding.shard_leading(ps, m2, "sweep")
    rs1 = evaluate.rollout_seeds(env, pol, ps_sh, n_envs=8, key=key, mesh=m2, seed_axis="sweep")
    assert len(rs1.max_reward.sharding.device_set) == 4
    np.testing.assert_allclose(rs1.max_reward, rs0.max_reward, rtol=1e-6)
    np.testing.assert_array_equal(rs1.success, rs0.success)

    # 3) helpers
    b = sharding.shard_env(jnp.zeros((2, 8, 3)), m2, sweep_axis="sweep")
    assert b.sharding.spec == jax.sharding.PartitionSpec("sweep", "env")
    h = sharding.to_host(b)
    assert isinstance(h, np.ndarray) and h.shape == (2, 8, 3)
    try:
        sharding.shard_leading(jnp.zeros(3), m1, "env")
        raise AssertionError("expected ValueError")
    except ValueError as e:
        assert "multiple" in str(e)
    print("SHARDING-OK")
    """
)


def test_sharded_equals_unsharded_on_4_cpu_devices():
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )
    assert res.returncode == 0 and "SHARDING-OK" in res.stdout, res.stdout + res.stderr


def test_sweep_spec_grid_and_overrides():
    spec = sweep.SweepSpec(
        (0, 1), (sweep.parse_axis("train.lr=1e-3,3e-3"), sweep.parse_axis("policy.alpha=0,1")),
        (sweep.parse_axis("policy.width=8,16"),),
    )
    hp, seeds, cfgs = spec.points()
    assert hp["train.lr"].shape == (8,) and list(seeds) == [0, 1] * 4
    assert cfgs[2] == {"train.lr": 1e-3, "policy.alpha": 1}
    np.testing.assert_allclose(hp["policy.alpha"], [0, 0, 1, 1, 0, 0, 1, 1])
    assert spec.programs() == [{"policy.width": 8}, {"policy.width": 16}]
    base = {"train": sweep.ToyPolicyConfig(), "policy": sweep.ToyPolicyConfig()}
    out = sweep.apply_overrides(base, {"policy.width": 4})
    assert out["policy"].width == 4 and out["train"].width == 32
    with pytest.raises(ValueError, match="no field"):
        sweep.apply_overrides(base, {"policy.nope": 1})
    with pytest.raises(ValueError, match="prefix"):
        sweep.apply_overrides(base, {"model.width": 1})
    with pytest.raises(ValueError, match="NAME=v1"):
        sweep.parse_axis("lr")


def test_traceable_axes_detects_python_control_flow():
    def init(hp, key):
        if hp["b"] > 0:  # Python branch on a value: cannot be vmapped
            return hp["a"]
        return hp["a"] * 2

    prob = sweep.Problem(init=init, chunk=lambda hp, s, n: (s, {"loss": s}),
                         evaluate=lambda hp, s, k: {"score": s})
    ok, bad = sweep.traceable_axes(prob, {"a": np.ones(2, np.float32), "b": np.ones(2, np.float32)})
    assert ok == ["a"] and bad == ["b"]


SWEEP_ARGS = ["--target", "toy", "--seeds", "2", "--grid", "train.lr=3e-3,1e-2", "--steps", "20",
              "--chunks", "2", "--n-envs", "8", "--no-progress"]
METRICS = ("score", "success", "loss", "loss_first_chunk", "length")


class Killed(BaseException):
    """Stands for the process dying at that point (no cleanup of the checkpoint code runs)."""


def kill_after_step(at):
    """A CheckpointStore.save that dies right after committing step `at`."""
    real = checkpoint.CheckpointStore.save

    def save(self, step, state, meta):
        real(self, step, state, meta)
        if step == at:
            raise Killed

    return save


SWEEP_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_numpy_dtype_promotion", "standard")
    sys.path.insert(0, "tests")
    from experiments import sweep
    from wpjax import checkpoint
    from test_sharding import Killed, kill_after_step
    assert len(jax.devices()) == 4
    argv = sys.argv[2:] + ["--out", sys.argv[1]]
    checkpoint.CheckpointStore.save, real = kill_after_step(10), checkpoint.CheckpointStore.save
    try:
        sweep.main(argv)
        raise AssertionError("expected the kill")
    except Killed:
        pass
    checkpoint.CheckpointStore.save = real
    out = sweep.main(argv + ["--resume"])
    assert out["mesh"] == {"sweep": 4, "env": 1}, out["mesh"]
    print("ROWS=" + json.dumps(out["rows"]))
    """
)


def assert_rows_close(a_rows, b_rows, rtol):
    assert len(a_rows) == len(b_rows)
    for a, b in zip(a_rows, b_rows):
        assert a["train.lr"] == b["train.lr"] and a["seed"] == b["seed"]
        for k in METRICS:
            assert abs(a[k] - b[k]) <= rtol * max(1.0, abs(a[k])), (k, a, b)


@pytest.fixture(scope="module")
def toy_sweep(tmp_path_factory):
    """An uninterrupted toy sweep (2 lr x 2 seeds, 2 chunks of 10 steps): its dir and rows."""
    d = tmp_path_factory.mktemp("sweep") / "one"
    return d, sweep.main(SWEEP_ARGS + ["--out", str(d)])["rows"]


def test_sweep_cli_toy_outputs_and_its_program_run_directories(toy_sweep):
    d, rows = toy_sweep
    assert len(rows) == 4 and {r["seed"] for r in rows} == {0, 1}
    for name in ("sweep.md", "sweep.csv", "sweep.json", "results.json", "results.csv",
                 "sweep.png", "run_info.json"):
        assert (d / name).exists(), name
    md = (d / "sweep.md").read_text()
    assert "| Configuration | score | success | loss |" in md and "train.lr=0.01" in md
    assert all(r["loss"] < r["loss_first_chunk"] for r in rows)  # training went down
    # the one program trained through wpjax.train.drive: a fit-style run directory
    prog = d / "programs" / "0"
    assert checkpoint.CheckpointStore(prog / "ckpt").steps() == [10, 20]
    doc = json.loads((prog / "config.json").read_text())
    assert doc["seeds"] == [0, 1, 0, 1]
    assert doc["sweep"]["hp"] == {"train.lr": [3e-3, 3e-3, 1e-2, 1e-2]}
    assert doc["sweep"]["chunks"] == 2 and doc["sweep"]["evaluation"]["n_envs"] == 8
    metrics = [json.loads(s) for s in open(prog / "metrics.jsonl")]
    assert [m["step"] for m in metrics] == [10, 20]
    assert [r["loss"] for r in rows] == pytest.approx(metrics[-1]["loss_per_seed"], rel=1e-12)
    curves = [json.loads(s) for s in open(prog / "curves.jsonl")]
    assert [c["step"] for c in curves] == [20]
    assert [r["score"] for r in rows] == curves[0]["score"]
    assert not (d / runlock.LOCK_NAME).exists() and not (prog / runlock.LOCK_NAME).exists()
    with pytest.raises(errors.RunDirError, match="not a run of wpjax.train.fit"):
        train.load(prog)


def test_a_stopped_or_killed_sweep_resumes_to_the_same_numbers(toy_sweep, tmp_path, monkeypatch):
    d = tmp_path / "res"
    # a budget of 0 s: stopped before the first chunk, no tables
    part = sweep.main(SWEEP_ARGS + ["--out", str(d), "--max-seconds", "0"])
    assert part["complete"] is False and part["table"] is None
    assert not (d / "sweep.md").exists()
    # killed right after the checkpoint of chunk 1 (step 10 of 20), then resumed
    with monkeypatch.context() as m:
        m.setattr(checkpoint.CheckpointStore, "save", kill_after_step(10))
        with pytest.raises(Killed):
            sweep.main(SWEEP_ARGS + ["--out", str(d), "--resume"])
    assert checkpoint.CheckpointStore(d / "programs" / "0" / "ckpt").steps() == [0, 10]
    full = sweep.main(SWEEP_ARGS + ["--out", str(d), "--resume"])
    assert full["complete"] is True
    assert_rows_close(toy_sweep[1], full["rows"], 1e-6)
    # a finished sweep resumed: its recorded results, nothing trained or evaluated again
    monkeypatch.setattr(sharding, "sweep_map", None)  # any call would fail
    again = sweep.main(SWEEP_ARGS + ["--out", str(d), "--resume"])
    assert again["rows"] == full["rows"]


def _sweep_error(argv, capsys):
    """The one-line error of a sweep command line that must fail."""
    with pytest.raises(SystemExit) as e:
        sweep.main(argv)
    message = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(message.splitlines()) == 1, message
    assert message.startswith("python -m experiments.sweep: error: "), message
    return message


def test_a_sweep_run_directory_is_refused_replaced_or_locked(toy_sweep, tmp_path, capsys):
    d = tmp_path / "copy"
    shutil.copytree(toy_sweep[0], d)
    out = ["--out", str(d)]
    err = _sweep_error(SWEEP_ARGS + out, capsys)
    assert "holds a sweep" in err and "--resume continues it, --restart replaces it" in err
    other = [a.replace("3e-3,1e-2", "3e-3,2e-2") for a in SWEEP_ARGS]
    err = _sweep_error(other + out + ["--resume"], capsys)
    assert "program 0 (base) was run with other settings: sweep.hp.train.lr: " in err, err
    assert "[0.003, 0.003, 0.01, 0.01] in the checkpoint" in err and "--restart" in err
    err = _sweep_error(SWEEP_ARGS + out + ["--resume", "--n-envs", "16"], capsys)
    assert "sweep.evaluation.n_envs: 8 in the checkpoint, 16 asked" in err, err
    # --restart: the old sweep's programs and tables are gone (stopped at once by the budget)
    part = sweep.main(other + out + ["--restart", "--max-seconds", "0"])
    assert part["complete"] is False and not (d / "sweep.md").exists()
    assert checkpoint.CheckpointStore(d / "programs" / "0" / "ckpt").steps() == [0]
    doc = json.loads((d / "programs" / "0" / "config.json").read_text())
    assert doc["sweep"]["hp"]["train.lr"] == [3e-3, 3e-3, 2e-2, 2e-2]
    code = ("import sys; from wpjax.runlock import RunLock; l = RunLock(sys.argv[1]).acquire();"
            " print('held', flush=True); sys.stdin.read()")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    holder = subprocess.Popen([sys.executable, "-c", code, str(d)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "held"
        err = _sweep_error(SWEEP_ARGS + out + ["--resume"], capsys)
        assert f"is in use by pid {holder.pid}" in err, err
    finally:
        holder.communicate("")


def test_sweep_sharded_on_4_devices_resumes_to_the_unsharded_numbers(toy_sweep, tmp_path):
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["WPJAX_NO_TQDM"] = "1"
    res = subprocess.run(
        [sys.executable, "-c", SWEEP_SCRIPT, str(tmp_path / "four"), *SWEEP_ARGS], cwd=ROOT,
        env=env, capture_output=True, text=True, timeout=400,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    rows4 = json.loads(res.stdout.split("ROWS=")[1].splitlines()[0])
    assert_rows_close(toy_sweep[1], rows4, 1e-4)
