"""experiments.protocol on a toy table: two tiny diffusion policies, evaluations without an env.

The toy evaluation samples each policy's actions on fixed observations (the policy's own
`act`, so it depends on the trained params) and turns them into per-rollout 0/1 outcomes;
the learning curve is the mean action. Everything compiles in seconds on the CPU.
"""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import numpy as np
import pytest

from experiments import bundle as B
from experiments import protocol
from wpjax import data as wdata
from wpjax.algos import diffusion
from wpjax.nn import TDiffConfig
from wpjax.train import TrainConfig

N_ROLLOUTS = 6


def _dataset(seed: int = 0) -> wdata.EpisodeDataset:
    rng = np.random.default_rng(seed)
    n = 48
    return wdata.EpisodeDataset.create(
        rng.uniform(0, 512, (n, 20)).astype(np.float32),
        rng.uniform(0, 512, (n, 2)).astype(np.float32), np.array([24, 48], np.int64))


@functools.cache
def _policy(width: int):
    trunk = TDiffConfig.quick(horizon=8, n_obs_steps=2, n_layer=1, n_head=1, n_emb=width)
    cfg = dataclasses.replace(diffusion.quick(), trunk=trunk, horizon=8, n_obs_steps=2,
                              n_action_steps=4).with_sampling(sampler="ddim", denoising_steps=2)
    return diffusion.make_policy(cfg)


OBS = np.random.default_rng(1).uniform(0, 512, (N_ROLLOUTS, 2, 20)).astype(np.float32)


@functools.cache
def _sampler(policy):
    """jit of (params (n_seeds, ...), key) -> (n_seeds, N_ROLLOUTS, 2) first actions."""
    def sample(params, key):
        keys = jax.random.split(key, N_ROLLOUTS)

        def one(p):
            return jax.vmap(lambda o, k: policy.act(p, o, key=k)[0])(OBS, keys)

        return jax.vmap(one)(params)

    return jax.jit(sample)


def _actions(policy, params, seed: int) -> np.ndarray:
    """(n_seeds, N_ROLLOUTS, 2): the first action of each rollout's observation."""
    return np.asarray(_sampler(policy)(params, jax.random.PRNGKey(seed)), np.float64)


def make_spec(dataset, *, eval_seed: int = 0, calls: dict | None = None, steps: int = 4,
              budget=None, only: str | None = None) -> protocol.TableSpec:
    calls = {} if calls is None else calls
    train = dataclasses.replace(TrainConfig.quick(), steps=steps, batch_size=4, log_every=1,
                                ckpt_every=2, ema=True)
    methods = (protocol.MethodRun("dp_t", "DP-T (toy)", _policy(8), train),
               protocol.MethodRun("dp_wavelet", "DP-W (toy)", _policy(12), train))
    methods = tuple(m for m in methods if only in (None, m.key))

    def run(m, params):
        calls[m.key] = calls.get(m.key, 0) + 1
        a = _actions(m.policy, params, eval_seed)
        return {"max_reward": (a[..., 0] > 256).astype(np.float64),
                "rollout_success": (a[..., 1] > 256).astype(np.float64)}

    def curve(m, like):
        assert jax.tree.structure(like) is not None  # shapes of the eval params

        def point(step, params):
            return {"score": _actions(m.policy, params, 7)[..., 0].mean(axis=1) / 512}

        return point

    evaluation = protocol.Evaluation(
        name="eval", settings=lambda m: {"eval_seed": eval_seed, "n": N_ROLLOUTS}, run=run)
    return protocol.TableSpec(
        experiment="pusht", table_id="toy-table", title="toy", preset="tiny",
        budget_label="tiny preset: toy budget", methods=methods, seeds=(0, 1),
        dataset=dataset, evaluations=(evaluation,),
        outcomes=lambda a: {"score": a["max_reward"], "success": a["rollout_success"]},
        curve=curve, evaluate_every=2, budget=budget)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished toy table in one chunk: (run dir, spec, eval calls)."""
    run_dir = tmp_path_factory.mktemp("toy") / "run"
    calls: dict = {}
    spec = make_spec(_dataset(), calls=calls)
    d = protocol.open_run_dir("toy", "tiny", out=run_dir, resume=False, restart=False)
    res = protocol.run_table(spec, d, progress=False)
    assert res.finished
    return run_dir, spec, dict(calls)


def _tables(run_dir):
    bundle = run_dir / "bundle" / "toy-table"
    per_seed = json.loads((bundle / B.PER_SEED_FILE).read_text())
    return per_seed, (bundle / B.TABLE_FILE).read_text()


def test_a_finished_table_has_its_evaluations_curves_and_bundle(finished):
    run_dir, spec, calls = finished
    assert calls == {"dp_t": 1, "dp_wavelet": 1}
    for m in ("dp_t", "dp_wavelet"):
        doc = json.loads((run_dir / m / "eval.json").read_text())
        assert doc["fingerprint"]["parts"]["settings"] == {"eval_seed": 0, "n": N_ROLLOUTS}
        assert (run_dir / m / "eval.npz").is_file()
    per_seed, table = _tables(run_dir)
    assert per_seed["outcomes"]["dp_t"]["score"]  # the per-rollout outcomes the claims used
    assert "DP-W (toy) > DP-T (toy) on score" in table
    manifest = B.read_manifest(run_dir / "bundle" / "toy-table")
    assert manifest["budget"] == "tiny preset: toy budget"
    assert [c["claim_id"] for c in manifest["claims"]] == ["table3.score.dp_wavelet-vs-dp_t"]
    assert (run_dir / protocol.CURVES_PNG).read_bytes()[:4] == b"\x89PNG"
    status = json.loads((run_dir / protocol.STATUS_FILE).read_text())
    assert status["finished"] is True
    rows = [json.loads(x) for x in (run_dir / protocol.CHUNKS_FILE).read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["stopped"] is None


def test_chunked_run_equals_the_unchained_one(finished, tmp_path):
    """A chunk stopped inside training (as --max-seconds stops one), then resumed, gives the
    evaluation, the curve and the table of the run that went through in one chunk."""
    run_dir, _, _ = finished
    spec = make_spec(_dataset(), only="dp_t")
    d = protocol.open_run_dir("toy", "tiny", out=tmp_path / "chunked", resume=False,
                              restart=False)
    first = protocol.run_table(spec, d, progress=False, stop_at=2)
    assert not first.finished and "dp_t at step 2 of 4" in first.stopped
    assert json.loads((d / protocol.STATUS_FILE).read_text())["finished"] is False
    assert not (d / "dp_t" / "eval.json").exists()
    d = protocol.open_run_dir("toy", "tiny", out=tmp_path / "chunked", resume=True,
                              restart=False)
    second = protocol.run_table(spec, d, progress=False)
    assert second.finished
    with np.load(run_dir / "dp_t" / "eval.npz") as a, np.load(d / "dp_t" / "eval.npz") as b:
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
    (pa, _), (pb, tb) = _tables(run_dir), _tables(d)
    assert pa["outcomes"]["dp_t"] == pb["outcomes"]["dp_t"]
    assert pa["curves"]["score"]["dp_t"] == pb["curves"]["score"]["dp_t"]
    assert pb["curves"]["score"]["dp_t"]["steps"] == [2, 4]  # the point before the stop too
    assert "| DP-T (toy) | 2 |" in tb
    assert len((d / protocol.CHUNKS_FILE).read_text().splitlines()) == 2


def test_finished_methods_are_reused_and_stale_evaluations_are_not(finished, tmp_path):
    import shutil

    run_dir, _, _ = finished
    d = tmp_path / "copy"
    shutil.copytree(run_dir, d)
    calls: dict = {}
    protocol.run_table(make_spec(_dataset(), calls=calls), d, progress=False)
    assert calls == {}  # both evaluations matched: nothing trained or evaluated again
    calls = {}
    res = protocol.run_table(make_spec(_dataset(), calls=calls, eval_seed=1), d,
                             progress=False)
    assert calls == {"dp_t": 1, "dp_wavelet": 1} and res.finished  # another eval seed
    doc = json.loads((d / "dp_t" / "eval.json").read_text())
    assert doc["fingerprint"]["parts"]["settings"]["eval_seed"] == 1
    fp = protocol.evaluation_fingerprint("x", "eval", {"eval_seed": 0})
    arrays, why = protocol.load_evaluation(d / "dp_t", "eval", fp)
    assert arrays is None and "training" in why and "eval_seed" in why


def test_a_damaged_evaluation_file_is_evaluated_again(finished, tmp_path):
    import shutil

    run_dir, _, _ = finished
    d = tmp_path / "copy"
    shutil.copytree(run_dir, d)
    npz = d / "dp_t" / "eval.npz"
    npz.write_bytes(npz.read_bytes()[:-8] + b"garbage!")
    calls: dict = {}
    protocol.run_table(make_spec(_dataset(), calls=calls), d, progress=False)
    assert calls == {"dp_t": 1}


def test_run_directories_are_protected(tmp_path):
    d = tmp_path / "r"
    assert protocol.open_run_dir("toy", "tiny", out=d, resume=False, restart=False) == d
    (d / protocol.RUN_FILE).write_text("{}")
    (d / "dp_t").mkdir()
    (d / "dp_t" / "eval.json").write_text("{}")
    with pytest.raises(protocol.ProtocolError, match="--resume continues it, --restart"):
        protocol.open_run_dir("toy", "tiny", out=d, resume=False, restart=False)
    assert protocol.open_run_dir("toy", "tiny", out=d, resume=True, restart=False) == d
    protocol.open_run_dir("toy", "tiny", out=d, resume=False, restart=True)
    assert list(d.iterdir()) == []  # every output of the old run is gone
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("not a run")
    with pytest.raises(protocol.ProtocolError, match="no table run"):
        protocol.open_run_dir("toy", "tiny", out=other, resume=False, restart=True)
    assert (other / "mine.txt").exists()
    with pytest.raises(protocol.ProtocolError, match="exclude each other"):
        protocol.open_run_dir("toy", "tiny", out=d, resume=True, restart=True)


def test_resume_without_out_takes_the_newest_started_run(tmp_path):
    root = tmp_path / "runs"
    with pytest.raises(protocol.ProtocolError, match="pass --out"):
        protocol.open_run_dir("toy", "tiny", out=None, resume=True, restart=False, root=root)
    started = root / "toy" / "20260101-000000-tiny"
    started.mkdir(parents=True)
    (started / protocol.RUN_FILE).write_text("{}")
    (root / "toy" / "20260102-000000-tiny").mkdir()  # newer, empty: a run that failed early
    (root / "toy" / "20260103-000000-gpu").mkdir()  # another preset
    got = protocol.open_run_dir("toy", "tiny", out=None, resume=True, restart=False, root=root)
    assert got == started


def test_a_resumed_run_must_be_the_same_table(finished, tmp_path):
    import shutil

    run_dir, _, _ = finished
    d = tmp_path / "copy"
    shutil.copytree(run_dir, d)
    with pytest.raises(protocol.ProtocolError, match="another table run"):
        protocol.run_table(make_spec(_dataset(), steps=6), d, progress=False)


def test_spec_checks_equal_steps_and_evaluation_names():
    spec = make_spec(_dataset())
    longer = dataclasses.replace(spec.methods[1], train=dataclasses.replace(
        spec.methods[1].train, steps=8))
    with pytest.raises(ValueError, match="same number of steps"):
        dataclasses.replace(spec, methods=(spec.methods[0], longer))
    with pytest.raises(ValueError, match="distinct identifiers"):
        dataclasses.replace(spec, evaluations=spec.evaluations * 2)
    assert spec.n_curve_points == 2 and dataclasses.replace(
        spec, evaluate_every=3).n_curve_points == 2


def test_budget_sums_and_projection_warns_when_over():
    mb = protocol.MethodBudget(step_seconds=0.01, compile_seconds=10.0,
                               curve_compile_seconds=5.0, curve_point_seconds=1.0,
                               eval_seconds={"eval": 20.0})
    assert mb.seconds(1000, 3) == 10.0 + 10.0 + (5.0 + 2.0) + 20.0
    budget = protocol.Budget(device="a CPU", limit_seconds=100.0, setup_seconds=3.0,
                             chunk_seconds=50.0, chunk_overhead_seconds=5.0,
                             methods={"dp_t": mb, "dp_wavelet": mb})
    work = 3.0 + 2 * 47.0
    assert budget.total_seconds(1000, 3) == work + 3 * 5.0  # ceil(97 / 45) = 3 chunks
    assert budget.curve_share(1000, 3) == pytest.approx(14.0 / (work + 15.0))
    assert "of the 2 min budget (a CPU)" in budget.arithmetic(1000, 3)
    spec = make_spec(_dataset(), budget=budget)
    chunk = protocol._Chunk.__new__(protocol._Chunk)
    chunk.previous, chunk.t0 = [{"seconds": 40.0}], __import__("time").monotonic()
    proj = protocol._Projection(spec, chunk, spec.methods[0], [], 0)
    fast = proj.message(0.001, 2)
    assert not fast.startswith("WARNING") and "projected table time" in fast
    slow = proj.message(100.0, 2)  # 2 steps left at 100 s each: over the 100 s budget
    assert slow.startswith("WARNING") and "toy budget" in slow


def test_bundle_dir_defaults_and_refusals(tmp_path):
    assert protocol.check_bundle_dir(None, "gpu") == protocol.REPO_RESULTS
    assert protocol.check_bundle_dir(None, "quick") is None
    assert protocol.check_bundle_dir(tmp_path, "tiny") == tmp_path
    with pytest.raises(protocol.ProtocolError, match="only the table presets"):
        protocol.check_bundle_dir(protocol.REPO_RESULTS, "quick")


def test_curve_series_lays_rows_out_per_metric():
    rows = {"a": [{"step": 4, "time": 1.0, "score": [0.3, 0.4], "eval_seconds": 1.0},
                  {"step": 2, "time": 0.0, "score": [0.1, 0.2], "eval_seconds": 1.0}]}
    s = protocol.curve_series(rows)
    np.testing.assert_array_equal(s["score"]["a"]["steps"], [2, 4])
    np.testing.assert_array_equal(s["score"]["a"]["values"], [[0.1, 0.3], [0.2, 0.4]])


def test_precompiled_programs_are_found_by_their_first_call_and_errors_come_back(caplog):
    import logging

    f = jax.jit(lambda x: (x * 2.0).sum())
    like = jax.ShapeDtypeStruct((3,), np.float32)
    done = protocol.Precompiled.start(lambda: protocol.lower_and_compile(f, like))
    done.wait()

    def compiles(x):
        caplog.clear()
        with caplog.at_level(logging.WARNING), jax.log_compiles(True):
            f(x)
        return [r for r in caplog.records if "Compiling" in r.getMessage()]

    assert compiles(np.ones(3, np.float32)) == []  # compiled in the background already
    assert compiles(np.ones(4, np.float32))  # another shape compiles at its call
    assert protocol.lower_and_compile(lambda x: x, like) is False  # nothing to lower

    def broken():
        raise RuntimeError("no such program")

    with pytest.raises(RuntimeError, match="no such program"):
        protocol.Precompiled.start(broken).wait()
