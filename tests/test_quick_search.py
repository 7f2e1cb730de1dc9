"""experiments.bench.quick_search: the grid, the curve recorder (same numbers as a separate
evaluation, exact across a stop and --resume), the summary's verdicts and the cost sums."""

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from experiments import pusht
from experiments.bench import quick_search as qs
from wpjax import data as wdata
from wpjax.algos import diffusion
from wpjax.train import fit

TINY = qs.Candidate(
    qs.candidate("tiny", n_demos=2, n_emb=8, n_layer=1, n_head=1, horizon=8, n_action_steps=4,
                 steps=4, batch_size=8, lr=1e-3, warmup=1, n_eval_envs=3, n_protocol=2,
                 expert_batch=2, log_every=2),
    "seconds-scale preset of the tests")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """Demo files of Push-T shapes (obs 20, action 2) where load_or_collect looks for them."""
    d = tmp_path_factory.mktemp("demos")
    rng = np.random.default_rng(0)
    n = 60
    ds = wdata.EpisodeDataset.create(rng.uniform(0, 512, (n, 20)).astype(np.float32),
                                     rng.uniform(0, 512, (n, 2)).astype(np.float32),
                                     np.array([30, 60], np.int64))
    wdata.save_npz(qs.demo_path(d, 2, 0), ds)
    return d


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
        assert qs.curve_steps(p.train.steps, 5, p.train.log_every)[-1] == p.train.steps
        assert qs.describe(p)["steps"] == p.train.steps


def test_curve_steps_are_chunk_multiples_ending_at_the_last_step():
    assert qs.curve_steps(3000, 5, 100) == [600, 1200, 1800, 2400, 3000]
    assert qs.curve_steps(1000, 3, 100) == [300, 700, 1000]
    assert qs.curve_steps(400, 4, 100) == [100, 200, 300, 400]
    with pytest.raises(ValueError, match="--points"):
        qs.curve_steps(400, 5, 100)
    with pytest.raises(ValueError, match="multiple of log_every"):
        qs.curve_steps(450, 2, 100)


def test_only_selects_in_grid_order_and_names_the_flag():
    assert [c.name for c in qs.select(["w96-lv1", "quick"])] == ["quick", "w96-lv1"]
    assert len(qs.select(None)) == len(qs.GRID)
    with pytest.raises(SystemExit, match="--only: unknown"):
        qs.select(["nope"])
    with pytest.raises(SystemExit):
        qs.parser().parse_args(["--train", "--methods", "dp_x"])
    with pytest.raises(SystemExit):  # a mode is required, and only one
        qs.parser().parse_args(["--cost", "--train"])


class _Budget(qs.Budget):
    """Unlimited for the first `calls` questions, then none left (a deterministic stop)."""

    def __init__(self, calls: float):
        super().__init__(None)
        self.calls = calls

    def remaining(self) -> float:
        self.calls -= 1
        return math.inf if self.calls >= 0 else 0.0


def test_curve_matches_a_separate_evaluation_across_a_stop_and_resume(tmp_path, data_dir):
    kw = dict(out=tmp_path / "search", data_dir=data_dir, seeds=[0, 1], n_points=2,
              eval_reserve_s=1.0, methods=("dp_t",))
    # one training segment and its evaluation (3 budget questions), then no time left
    rec = qs.train_candidate(TINY, budget=_Budget(3), resume=False, **kw)
    pts = rec["methods"]["dp_t"]["points"]
    assert [p["step"] for p in pts] == [2] and not rec["finished"]
    assert (tmp_path / "search" / "tiny" / "dp_t" / "ckpt").is_dir()
    with pytest.raises(SystemExit, match="other settings"):
        qs.train_candidate(TINY, budget=_Budget(math.inf), resume=True,
                           **{**kw, "seeds": [0, 2]})
    rec = qs.train_candidate(TINY, budget=_Budget(math.inf), resume=True, **kw)
    pts = rec["methods"]["dp_t"]["points"]
    assert [p["step"] for p in pts] == [2, 4] and rec["finished"]
    assert all(len(p["score"]) == 2 and len(p["protocol_success"]) == 2 for p in pts)
    assert pts[1]["loss"] is not None and math.isfinite(pts[1]["loss"])

    # the same 4 steps in one uninterrupted fit, evaluated separately with the same key
    preset = TINY.preset
    cfg = preset.policy_config("dp_t")
    ds = qs.load_demos(data_dir, preset, 0)
    fr = fit(diffusion.make_policy(cfg), preset.train, ds, seeds=[0, 1],
             run_dir=tmp_path / "ref", progress=False)
    ref = pusht.evaluate_method(qs.shared_env(), qs.eval_policy(cfg, preset),
                                fr.trainer.eval_params(fr.states), preset,
                                n_envs=preset.n_eval_envs, key=jax.random.PRNGKey(0))
    for k in ("score", "success", "protocol_score", "protocol_success"):
        np.testing.assert_allclose(pts[1][k], ref[k], rtol=0, atol=1e-6, err_msg=k)

    on_disk = json.loads((tmp_path / "search" / "tiny" / "curve.json").read_text())
    assert on_disk["methods"]["dp_t"]["points"] == pts
    assert (tmp_path / "search" / "tiny" / "curves.png").read_bytes()[:4] == b"\x89PNG"
    rows = qs.write_summary(tmp_path / "search")
    assert [r["steps"] for r in rows] == ["4/4"]
    assert "| tiny | DP-Transformer | 4/4 |" in (tmp_path / "search" / "search.md").read_text()


def _record(name, curves):
    """A curve record as train_candidate writes it; curves: method -> (points, seeds) scores."""
    methods = {}
    for method, scores in curves.items():
        pts = [{"step": 100 * (i + 1), "score": list(s), "success": [0.0] * len(s),
                "protocol_score": list(s), "protocol_success": [0.0] * len(s), "eval_s": 2.0,
                "loss": 0.1} for i, s in enumerate(scores)]
        methods[method] = {"points": pts, "train_s": 10.0, "finished": True}
    return {"name": name, "preset": qs.describe(TINY.preset), "methods": methods}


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
        qs.save_json(tmp_path / name / "curve.json", {**rec, "name": name})
    rows = qs.write_summary(tmp_path)
    assert [r["candidate"] for r in rows] == ["a", "a", "b", "b"]
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((tmp_path / "search.json").read_text())
    assert [c["name"] for c in summary["candidates"]] == ["a", "b"]


@pytest.mark.slow
def test_cost_parts_are_measured_and_sum_to_the_estimate(data_dir):
    six = dataclasses.replace(TINY, preset=dataclasses.replace(
        TINY.preset, name="six", train=dataclasses.replace(TINY.preset.train, steps=6)))
    ds = qs.load_demos(data_dir, six.preset, 0)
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


def test_list_prints_every_candidate(capsys):
    qs.main(["--list"])
    out = capsys.readouterr().out
    assert all(name in out for name in qs.GRID)
