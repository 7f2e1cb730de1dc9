"""experiments.bench.quick_search: the grid, the curve recorder (same numbers as a separate
evaluation, exact across a stop and a resume), the summary's verdicts, the cost sums and the
CLI's one-line refusals."""

import dataclasses
import math

import jax
import numpy as np
import pytest

from experiments import cli, pusht
from experiments.bench import quick_search as qs
from wpjax import data as wdata
from wpjax.algos import diffusion
from wpjax.train import load

TINY = qs.GRID[qs.SMOKE]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """Demo files of Push-T shapes (obs 20, action 2) where load_demos looks for them."""
    d = tmp_path_factory.mktemp("demos")
    rng = np.random.default_rng(0)
    n = 60
    ds = wdata.EpisodeDataset.create(rng.uniform(0, 512, (n, 20)).astype(np.float32),
                                     rng.uniform(0, 512, (n, 2)).astype(np.float32),
                                     np.array([30, 60], np.int64))
    wdata.save_npz(qs.demo_path(2, 0, d), ds)
    return d


def test_demo_path_is_experiments_pusht_file(tmp_path):
    assert qs.demo_path(50, 3) == pusht.default_data_path(50, 3)
    assert qs.demo_path(50, 3, tmp_path) == tmp_path / pusht.default_data_path(50, 3).name


def test_grid_candidates_train_both_methods_alike():
    assert qs.GRID["quick"].preset == pusht.quick()
    for name, cand in qs.GRID.items():
        assert cand.name == name and cand.why
        p = cand.preset
        assert [m for m, _ in p.policies] == list(qs.METHODS)
        t, w = p.policy_config("dp_t"), p.policy_config("dp_wavelet")
        for field in ("horizon", "n_obs_steps", "n_action_steps"):
            assert getattr(t, field) == getattr(w, field), (name, field)
        for field in ("horizon", "n_obs_steps", "n_layer", "n_head", "n_emb"):
            assert getattr(t.trunk, field) == getattr(w.trunk, field), (name, field)
        assert t.trunk.horizon == t.horizon
        assert t.n_obs_steps - 1 + t.n_action_steps <= t.horizon
        assert p.expert_batch == pusht.quick().expert_batch, name  # one demo file per n_demos
        points = 2 if name == qs.SMOKE else 5
        assert qs.curve_steps(p.train.steps, points, p.train.log_every)[-1] == p.train.steps
        assert qs.describe(p)["steps"] == p.train.steps
    # beside the cheap ones, candidates of DP's Push-T setting that could learn it
    dp_like = [n for n, c in qs.GRID.items()
               if (t := c.preset.policy_config("dp_t")).horizon == 16 and t.n_action_steps == 8
               and 64 <= t.trunk.n_emb <= 256 and 4 <= t.trunk.n_layer <= 8
               and 2000 <= c.preset.train.steps <= 6000]
    assert len(dp_like) >= 3, dp_like
    assert qs.SMOKE not in [c.name for c in qs.select(None)]


def test_curve_steps_are_chunk_multiples_ending_at_the_last_step():
    assert qs.curve_steps(3000, 5, 100) == [600, 1200, 1800, 2400, 3000]
    assert qs.curve_every(1000, 3, 100) == 400
    assert qs.curve_steps(1000, 3, 100) == [400, 800, 1000]
    assert qs.curve_steps(400, 4, 100) == [100, 200, 300, 400]
    assert qs.curve_steps(4, 2, 2) == [2, 4]
    with pytest.raises(ValueError, match="--points"):
        qs.curve_steps(400, 5, 100)
    with pytest.raises(ValueError, match="multiple of log_every"):
        qs.curve_steps(450, 2, 100)


def test_only_selects_in_grid_order_and_names_the_flag():
    assert [c.name for c in qs.select(["w96-lv1", "quick"])] == ["quick", "w96-lv1"]
    assert len(qs.select(None)) == len(qs.GRID) - 1
    assert [c.name for c in qs.select([qs.SMOKE])] == [qs.SMOKE]
    with pytest.raises(cli.UsageError, match="--only: unknown"):
        qs.select(["nope"])
    with pytest.raises(SystemExit):
        qs.parser().parse_args(["--train", "--methods", "dp_x"])
    with pytest.raises(SystemExit):  # a mode is required, and only one
        qs.parser().parse_args(["--cost", "--train"])


def test_user_errors_are_one_line_before_any_work(capsys, tmp_path):
    for argv, words in ((["--train", "--only", "nope"], "--only: unknown"),
                        (["--train", "--only", qs.SMOKE, "--points", "3"], "--points 3")):
        with pytest.raises(SystemExit) as e:
            qs.main([*argv, "--out", str(tmp_path / "o"), "--train-dir", str(tmp_path / "t")])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "t").exists()


def test_curve_matches_a_separate_evaluation_across_a_stop_and_resume(tmp_path, data_dir):
    out, train_dir = tmp_path / "search", tmp_path / "train"
    kw = dict(out=out, train_dir=train_dir, seeds=[0, 1], n_points=2, n_envs=None)
    ds = qs.load_demos(TINY.preset, 0, data_dir)
    run = dict(out=out, train_dir=train_dir, dataset=ds, eval_reserve_s=1.0, log=lambda s: None)
    rec = qs.open_record(TINY, resume=False, **kw)
    # no time left: the method does not start
    assert not qs.train_method(TINY, "dp_t", rec, budget=qs.Budget(0.0), **run)
    assert not (train_dir / TINY.name / "dp_t").exists()
    # the first chunk and its point, then a stop (checkpointed)
    assert not qs.train_method(TINY, "dp_t", rec, budget=qs.Budget(None), stop_at=2, **run)
    pts = rec["methods"]["dp_t"]["points"]
    assert [p["step"] for p in pts] == [2] and rec["methods"]["dp_t"]["step"] == 2
    assert (train_dir / TINY.name / "dp_t" / "ckpt").is_dir()
    with pytest.raises(cli.UsageError, match="other settings"):
        qs.open_record(TINY, resume=True, **{**kw, "seeds": [0, 2]})
    rec = qs.open_record(TINY, resume=True, **kw)  # from curve.json
    assert qs.train_method(TINY, "dp_t", rec, budget=qs.Budget(None), **run)
    m = rec["methods"]["dp_t"]
    pts = m["points"]
    assert [p["step"] for p in pts] == [2, 4] and m["finished"] and len(m["calls"]) == 2
    assert all(len(p["score"]) == 2 and len(p["protocol_success"]) == 2 for p in pts)
    assert pts[1]["loss"] is not None and math.isfinite(pts[1]["loss"])

    # the last checkpoint's params, evaluated separately with the same key (fit's own tests
    # check that a resumed run's params equal an uninterrupted one's)
    preset = TINY.preset
    loaded = load(train_dir / TINY.name / "dp_t")
    assert loaded.step == 4
    ref = pusht.evaluate_method(
        qs.shared_env(), diffusion.make_policy(pusht.eval_config(loaded.policy.config, preset)),
        loaded.params, preset, n_envs=preset.n_eval_envs, key=jax.random.PRNGKey(0))
    for k in qs.CURVE_KEYS:
        np.testing.assert_allclose(pts[1][k], ref[k], rtol=0, atol=1e-6, err_msg=k)

    on_disk = (out / TINY.name / "curve.json")
    assert qs.rundir.load_json(on_disk)["methods"]["dp_t"]["points"] == pts
    assert (out / TINY.name / "curves.png").read_bytes()[:4] == b"\x89PNG"
    rows = qs.write_summary(out)
    assert [r["steps"] for r in rows] == ["4/4"]
    assert "| tiny | DP-Transformer | 4/4 |" in (out / "search.md").read_text()
    # a fresh (not resumed) record removes the candidate's old curve and training run
    qs.open_record(TINY, resume=False, **kw)
    assert not (train_dir / TINY.name).exists()
    assert qs.rundir.load_json(on_disk)["methods"] == {}


def _record(name, curves):
    """A curve record as train_method writes it; curves: method -> (points, seeds) scores."""
    methods = {}
    for method, scores in curves.items():
        pts = [{"step": 100 * (i + 1), "score": list(s), "success": [0.0] * len(s),
                "protocol_score": list(s), "protocol_success": [0.0] * len(s), "eval_s": 2.0,
                "loss": 0.1} for i, s in enumerate(scores)]
        methods[method] = {"points": pts, "wall_s": 10.0, "finished": True, "calls": []}
    return {"name": name, "preset": qs.describe(TINY.preset), "n_envs": 3, "methods": methods}


def test_summary_rise_and_rising_verdict_hand_computed(tmp_path):
    rec = _record("a", {"dp_t": [[0.2, 0.3], [0.5, 0.4]],        # both seeds rise
                        "dp_wavelet": [[0.2, 0.3], [0.6, 0.25]]})  # one seed falls
    rows = {r["method"]: r for r in qs.summary_rows([rec])}
    t, w = rows["DP-Transformer"], rows["DP-Wavelet"]
    assert t["rise"] == "+0.200" and t["rising"] == "yes"
    assert t["score"] == f"0.450 ± {np.std([0.5, 0.4], ddof=1):.3f}"
    assert t["curve (score)"] == "0.25 0.45"
    assert w["rise"] == "+0.175" and w["rising"] == "no"
    for name in ("a", "b"):
        qs.rundir.save_json(tmp_path / name / "curve.json", {**rec, "name": name})
    rows = qs.write_summary(tmp_path)
    assert [r["candidate"] for r in rows] == ["a", "a", "b", "b"]
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"
    summary = qs.rundir.load_json(tmp_path / "search.json")
    assert [c["name"] for c in summary["candidates"]] == ["a", "b"]


def test_step_ms_is_the_median_chunk_gap(tmp_path):
    path = tmp_path / "metrics.jsonl"
    # chunks of 100 steps at 2 s, one gap holding an evaluation, one a shorter last chunk
    times = [(100, 10.0), (200, 12.0), (300, 24.0), (400, 26.0), (500, 28.0), (550, 29.5)]
    path.write_text("".join(f'{{"step": {s}, "time": {t}, "loss": 1.0}}\n' for s, t in times))
    assert qs.step_ms(path, 100) == pytest.approx(20.0)
    assert math.isnan(qs.step_ms(tmp_path / "missing.jsonl", 100))


@pytest.mark.slow
def test_cost_parts_are_measured_and_sum_to_the_estimate(data_dir):
    six = dataclasses.replace(TINY, preset=dataclasses.replace(
        TINY.preset, name="six", train=dataclasses.replace(TINY.preset.train, steps=6)))
    ds = qs.load_demos(six.preset, 0, data_dir)
    rows = qs.measure_cost([six], {"six": ds}, seeds=2, repeats=2, eval_repeats=1,
                           methods=("dp_t",))["six"]
    r = rows["dp_t"]
    assert len(r["chunk_s_all"]) == 2 and r["chunk_s"] == np.median(r["chunk_s_all"])
    assert r["step_ms"] == pytest.approx(1e3 * r["chunk_s"] / 2)
    for k in ("init_s", "compile_s", "val_s", "chunk_s", "eval_first_s", "eval_s"):
        assert r[k] > 0, k
    assert r["eval_compile_s"] == pytest.approx(r["eval_first_s"] - r["eval_s"])
    # 6 steps in chunks of 2: three chunks
    assert r["fit_s"] == pytest.approx(r["init_s"] + r["compile_s"] + r["val_s"]
                                       + 3 * r["chunk_s"])
    assert qs.estimate(rows, 7.0) == pytest.approx(7.0 + r["fit_s"] + r["eval_first_s"])


def test_cost_estimate_scales_with_the_baseline():
    r = {"params": 10, "init_s": 1.0, "compile_s": 2.0, "val_s": 0.5, "eval_first_s": 4.0,
         "eval_s": 3.0, "eval_compile_s": 1.0, "chunk_s": 0.25, "step_ms": 125.0, "fit_s": 5.0}
    rows = {"dp_t": r, "dp_wavelet": {**r, "fit_s": 6.0}}
    assert qs.estimate(rows, 7.0) == pytest.approx(7.0 + 5.0 + 4.0 + 6.0 + 4.0)
    # scaling: the baseline's 600 s (90 of them install) times the ratio of the estimates
    assert qs.scaled(300.0, 200.0, 600.0, 90.0) == pytest.approx(510.0 * 1.5 + 90.0)
    results = [{"name": "quick", "collect_s": 7.0, "estimate_s": 200.0, "methods": rows},
               {"name": "big", "collect_s": 7.0, "estimate_s": 300.0, "methods": rows}]
    table = qs.cost_rows(results, baseline="quick", baseline_s=600.0, install_s=90.0,
                         budget_s=720.0)
    assert [(t["candidate"], t["method"], t["x quick"], t["fits"]) for t in table] == [
        ("quick", "DP-Transformer", 1.0, "yes"), ("quick", "DP-Wavelet", 1.0, "yes"),
        ("big", "DP-Transformer", 1.5, "no"), ("big", "DP-Wavelet", 1.5, "no")]
    assert table[0]["README s"] == pytest.approx(600.0)


def test_list_prints_every_candidate_but_the_smoke_one(capsys):
    qs.main(["--list"])
    out = capsys.readouterr().out
    assert all(name in out for name in qs.GRID if name != qs.SMOKE)
    assert f"\n{qs.SMOKE} " not in out
