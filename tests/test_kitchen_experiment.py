"""experiments.kitchen: table math from known task orders, presets and their budgets, shared
starts, evaluation fingerprints, run directories, and tiny runs end to end (curves, decisions,
bundles, chunked against unchained, stale evaluations, the eval command)."""

import csv
import dataclasses
import functools
import json
import math
import shutil

import jax
import numpy as np
import pytest

from envs import kitchen as K
from experiments import bundle as B
from experiments import kitchen as X
from experiments import protocol, rundir
from wpjax.algos import bet, vqbet
from wpjax.nn import WaveletConfig
from wpjax.train import TrainConfig


def _orders(rows, max_tasks=7):
    """List of task-id lists -> (n, max_tasks) -1 padded."""
    a = np.full((len(rows), max_tasks), -1, np.int32)
    for i, r in enumerate(rows):
        a[i, : len(r)] = r
    return a


def test_seed_metrics_known_orders():
    # seed 0: 4 rollouts completing 0, 1, 4, 5 tasks; seed 1: 2 x "mk" and 2 x "mkbl"
    s0 = _orders([[], [5], [5, 6, 0, 2], [5, 6, 0, 2, 3]])
    s1 = _orders([[5, 6], [5, 6], [5, 6, 0, 2], [5, 6, 0, 2]])
    m = X.seed_metrics(np.stack([s0, s1]))
    np.testing.assert_allclose(m["T1"], [0.75, 1.0])
    np.testing.assert_allclose(m["T2"], [0.5, 1.0])
    np.testing.assert_allclose(m["T3"], [0.5, 0.5])
    np.testing.assert_allclose(m["T4"], [0.5, 0.5])
    np.testing.assert_allclose(m["T5"], [0.25, 0.0])
    # seed 0: four distinct strings ('', 'm', 'mkbl', 'mkbls') -> 2 bits; seed 1: 1 bit
    np.testing.assert_allclose(m[X.ENT_COL], [2.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(m[X.NATS_COL], [2 * math.log(2), math.log(2)], atol=1e-12)
    np.testing.assert_allclose(m[X.DISTINCT_COL], [4, 2])
    counts = dict(X.order_counts(np.stack([s0, s1])))
    assert counts == {"": 1, "m": 1, "mkbl": 3, "mkbls": 1, "mk": 2}
    c = X.curve_metrics(np.stack([s0, s1]))
    assert list(c) == list(X.CURVE_METRICS)
    np.testing.assert_allclose(c["entropy_bits"], [2.0, 1.0], atol=1e-12)
    with pytest.raises(ValueError, match="orders"):
        X.seed_metrics(s0)


def test_tables_math_and_reference_rows(tmp_path):
    s0 = _orders([[5, 6, 0, 2]] * 3 + [[]])  # T1..T4 = 0.75
    s1 = _orders([[5, 6, 0, 2]] * 1 + [[]] * 3)  # T1..T4 = 0.25
    res = {m: X.seed_metrics(np.stack([s0, s1])) for m in X.MAIN_METHODS + X.ABLATION_METHODS}
    tables = X.make_tables(res, demo_bits=2.9, n_demos=566, n_envs=4, n_seeds=2, preset="t",
                           budget="t preset: 10 steps per method")
    assert set(tables) == {"table1", "table2", "table5", "table6"}
    t1 = tables["table1"]
    j = t1.to_json()
    rows = {r["method"]: r for r in j["rows"]}
    cell = rows["BeT"]["cells"]["T1"]
    assert cell["mean"] == pytest.approx(0.5) and cell["n"] == 2
    assert cell["std"] == pytest.approx(np.std([0.75, 0.25], ddof=1))  # sample std
    assert rows["BeT"]["cells"]["T5"]["mean"] == 0.0
    ref = rows["Ours (paper, reference)"]
    assert ref["reference"] and ref["cells"]["T4"] == {"mean": 0.339, "std": 0.071, "n": 3}
    assert rows["VQ-BeT (paper, reference)"]["cells"]["T1"]["mean"] == 0.950
    md = t1.to_markdown()
    assert "0.500 ± 0.354" in md and "*0.948 ± 0.034*" in md and "NOT the Franka kitchen" in md
    assert "shared by every seed and method" in md and "Budget: t preset: 10 steps" in md
    t2 = {r["method"]: r for r in tables["table2"].to_json()["rows"]}
    assert t2["Demonstrations (ours, 566)"]["cells"][X.ENT_COL]["mean"] == 2.9
    assert t2["Demonstrations (paper, reference)"]["cells"][X.ENT_COL]["mean"] == 2.96
    assert t2["BeT (paper, reference)"]["cells"][X.ENT_COL] == {"mean": 2.506, "std": 0.078,
                                                               "n": 3}
    assert "bits" in tables["table2"].note
    t5 = {r["method"] for r in tables["table5"].to_json()["rows"]}
    assert {"Conv (paper, reference)", "Causal (paper, reference)"} <= t5
    t6 = {r["method"]: r for r in tables["table6"].to_json()["rows"]}
    assert t6["DB2 (paper, reference)"]["cells"]["T2"]["mean"] == 0.666
    assert t6["Haar (paper, reference)"]["cells"]["T1"]["std"] == 0.055
    # only the main methods: no ablation tables
    main = {m: res[m] for m in X.MAIN_METHODS}
    assert set(X.make_tables(main, demo_bits=None, n_demos=1, n_envs=4, n_seeds=2,
                             preset="t")) == {"table1", "table2"}


@pytest.mark.parametrize("argv,words", [
    (["--methods", "bet,nope"], "argument --methods: unknown 'nope'; choose from bet, vqbet"),
    (["--n-envs", "0"], "argument --n-envs: must be >= 1, got 0"),
    (["--steps", "0"], "argument --steps: must be >= 1, got 0"),
    (["--n-demos", "0"], "argument --n-demos: must be >= 1, got 0"),
    (["--max-seconds", "-1"], "argument --max-seconds: must be a finite number >= 0"),
    (["--data-seed", "-3"], "argument --data-seed: must be >= 0, got -3"),
])
def test_bad_flags_are_one_line_errors(argv, words, user_error, tmp_path):
    err = user_error(X.main, ["--preset", "tiny", "--out", str(tmp_path / "run"), *argv])
    assert err.startswith("python -m experiments.kitchen: error: ") and words in err


def test_a_bad_demo_file_is_a_one_line_error_naming_it(user_error, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(np.random.default_rng(0).bytes(64))
    err = user_error(X.main, ["--preset", "tiny", "--out", str(tmp_path / "run"), "--data",
                              str(garbage)])
    assert f"--data {garbage}: cannot read dataset file" in err and "collect" in err


def test_bundles_of_quick_runs_never_go_into_results(user_error, tmp_path):
    err = user_error(X.main, ["--preset", "tiny", "--out", str(tmp_path / "run"), "--bundle",
                              str(rundir.REPO / "results")])
    assert "only the table presets (gpu, cpu) write into the repository's results/" in err
    assert not (tmp_path / "run").exists()  # refused before anything was made


def dataclass_equal_except(a, b, *fields):
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    for f in fields:
        da.pop(f)
        db.pop(f)
    return da == db


def test_presets_and_ablation_configs():
    p = X.paper()
    assert p.n_demos == 566 and p.n_eval_envs >= 1000 and p.train.batch_size == 64
    assert p.train.lr == 1e-4 and p.train.weight_decay == 0.1
    wav = p.policy_config("wavelet_bet")
    assert isinstance(wav.trunk, WaveletConfig) and wav.trunk.n_levels == 4
    assert wav.n_bins == 64 and wav.window == 10 and wav.offset_scale == 1000.0
    assert p.policy_config("bet").trunk.n_layer == 6
    nc, haar, db2 = (p.policy_config(m) for m in X.ABLATION_METHODS)
    assert not nc.trunk.causal and nc.trunk.lifting == "learned"
    assert haar.trunk.lifting == "haar" and haar.trunk.causal
    assert db2.trunk.lifting == "db2"
    assert dataclass_equal_except(haar.trunk, wav.trunk, "lifting")
    # epochs -> steps from the training windows (batch 64): 6400 windows = 100 steps/epoch
    assert p.train_config("bet", 6400).steps == 5000
    assert p.train_config("wavelet_bet", 6400).steps == 10000
    assert p.train_config("wavelet_haar", 6400).steps == 10000
    assert p.train_config("vqbet", 6400, steps=7).steps == 7
    # a table of the paper preset trains every method for the longest of their epochs
    from wpjax import data as wdata

    rng = np.random.default_rng(0)
    ds = wdata.EpisodeDataset.create(rng.normal(size=(2000, 14)), rng.normal(size=(2000, 3)),
                                     np.arange(1, 21) * 100)
    spec = X.build_spec(X.TABLES[0], p, seeds=(0, 1, 2), dataset=ds, n_envs=4, eval_seed=0)
    windows = X.n_train_windows(X.make_policy("bet", p.policy_config("bet")), p.train, ds)
    assert {m.train.steps for m in spec.methods} == {
        p.train_config("wavelet_bet", windows).steps}
    q = X.quick()
    assert q.train_config("bet", 10).steps == q.train.steps and q.n_eval_envs == 64
    with pytest.raises(ValueError, match="method"):
        X.ablation_config(wav, "bet")
    with pytest.raises(TypeError, match="WaveletConfig"):
        X.ablation_config(p.policy_config("bet"), "wavelet_haar")
    with pytest.raises(ValueError, match="curve_envs"):
        dataclasses.replace(q, curve_points=3)


@pytest.mark.parametrize("name", ["gpu", "cpu"])
def test_table_presets_share_steps_and_fit_their_budget(name):
    """gpu: the paper's method configs and optimiser; both: one step count for every method
    (the schedule spans it), curve points on chunk boundaries, each table within its budget
    by the preset's own estimates (Wavelet-BeT counted once, in Tables 1/2), curves under 10%
    of it."""
    p = X.PRESETS[name]()
    methods = X.MAIN_METHODS + X.ABLATION_METHODS
    trains = {m: p.train_config(m, n_windows=116_000) for m in methods}
    assert {t.steps for t in trains.values()} == {p.steps}
    assert len({dataclasses.replace(t, steps=1) for t in trains.values()}) == 1
    t = trains["bet"]
    assert t.warmup == 0 and not t.cosine and t.decay_rate == 1.0  # constant lr: nothing cut
    every = p.curve_every(t)
    assert every % t.log_every == 0 and t.ckpt_every % t.log_every == 0
    assert t.steps // every == p.curve_points
    b = p.budget
    totals = {}
    for key, ms in (("t1t2", X.MAIN_METHODS), ("t5t6", X.ABLATION_METHODS)):
        totals[key] = b.total_seconds(p.steps, p.curve_points, ms)
        assert totals[key] <= b.limit_seconds
        assert b.curve_share(p.steps, p.curve_points, ms) <= 0.1
    assert p.n_eval_envs >= (1000 if name == "gpu" else 500) and p.curve_envs >= 64
    spec = X.build_spec(X.TABLES[0], p, seeds=(0, 1, 2), dataset=None, n_envs=p.n_eval_envs,
                        eval_seed=0)
    assert spec.n_curve_points == p.curve_points and spec.steps == p.steps
    assert spec.budget is b and spec.shared_starts and spec.table_id.startswith("kitchen-t1t2")
    if name == "gpu":
        assert p.policies == (("bet", bet.kitchen()), ("vqbet", vqbet.kitchen()),
                              ("wavelet_bet", bet.kitchen_wavelet()))
        assert dataclass_equal_except(t, TrainConfig.bet_kitchen(steps=p.steps), "log_every",
                                      "ckpt_every")
        assert p.steps == X.GPU_STEPS and p.n_demos == 566 and spec.table_id == "kitchen-t1t2"
        # the docstring's arithmetic
        assert (round(totals["t1t2"], 1), round(totals["t5t6"], 1)) == (928.5, 1340.0)
        assert "928.5 s" in X.gpu.__doc__ and "1340 s" in X.gpu.__doc__
    else:
        assert (round(totals["t1t2"]), round(totals["t5t6"])) == (3280, 2835)
        assert "3280 s" in X.cpu.__doc__ and "2835 s" in X.cpu.__doc__
        assert spec.table_id == "kitchen-t1t2-cpu"
        assert spec.budget_label.startswith("cpu preset: reduced budget: 10000 steps")


def test_tables_of_a_run():
    assert [t.table_id for t in X.tables_for(X.MAIN_METHODS)] == ["kitchen-t1t2"]
    assert [t.table_id for t in X.tables_for(["wavelet_bet", *X.ABLATION_METHODS])] == [
        "kitchen-t5t6"]
    both = X.tables_for([*X.MAIN_METHODS, *X.ABLATION_METHODS])
    assert [t.table_id for t in both] == ["kitchen-t1t2", "kitchen-t5t6"]
    (one,) = X.tables_for(["vqbet", "wavelet_bet"])  # not a whole table: one of its own
    assert one.table_id == "kitchen-vqbet-waveletbet" and one.methods == ("vqbet", "wavelet_bet")
    assert X.table_id(X.TABLES[1], "cpu") == "kitchen-t5t6-cpu"
    assert X.budget_label("tiny", steps=10, n_seeds=2, n_envs=4) == (
        "tiny preset: smoke budget: 10 steps per method, 2 seeds, 4 rollouts per seed")


def test_evaluation_settings_fingerprint_what_determines_it():
    """The evaluation's settings hold the env's settings, n_envs, the eval seed and the starts
    protocol; with the training's digest they make its fingerprint."""
    p = X.tiny()

    def fp(**kw):
        args = dict(seeds=(0, 1), dataset=None, n_envs=4, eval_seed=0) | kw
        spec = X.build_spec(X.TABLES[0], p, **args)
        (ev,) = spec.evaluations
        return protocol.evaluation_fingerprint("train-digest", ev.name, ev.settings(
            spec.methods[0]))

    base = fp()
    settings = base["parts"]["settings"]
    assert settings["protocol"] == X.EVAL_PROTOCOL and settings["n_envs"] == 4
    assert settings["env"]["episode_length"] == 280 and settings["eval_seed"] == 0
    others = [fp(eval_seed=1), fp(n_envs=8),
              fp(env=K.KitchenEnv(K.KitchenConfig(episode_length=100)))]
    assert len({base["digest"], *(o["digest"] for o in others)}) == 4


def test_help_lists_every_flag(capsys):
    with pytest.raises(SystemExit):
        X.main(["--help"])
    out = capsys.readouterr().out
    for flag in ("--seeds", "--preset", "--methods", "--out", "--resume", "--n-envs",
                 "--ablation", "--data", "--n-demos", "--data-seed", "--eval-seed", "--steps",
                 "--max-seconds", "--restart", "--bundle", "eval --run", "gpu", "cpu",
                 "NOT the Franka"):
        assert flag in out
    with pytest.raises(SystemExit):
        X.main(["eval", "--help"])
    out = capsys.readouterr().out
    for flag in ("--run", "--out", "--bundle", "--n-envs", "--eval-seed", "--methods"):
        assert flag in out


# ----------------------------------------------------------------------------- tiny runs


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One tiny run of Tables 1/2 (BeT, VQ-BeT, Wavelet-BeT; 2 seeds, 4 envs per seed)."""
    root = tmp_path_factory.mktemp("kitchen")
    out, data = root / "run", root / "demos.npz"
    argv = ["--preset", "tiny", "--seeds", "2", "--out", str(out), "--data", str(data)]
    X.main(argv)
    return out, data, argv


def test_shared_starts():
    """The evaluation's starts come from one key and go, whole, to every seed's rollout:
    the program gets (params, policy key, starts) with starts leading with (n_envs,), no
    seed axis (wpjax.evaluate.make_rollout shares a given init_state by all seeds,
    tests/test_evaluate.py)."""
    env = K.KitchenEnv(K.KitchenConfig())
    a = X.evaluation_starts(env, 3, key=jax.random.PRNGKey(5))
    b = X.evaluation_starts(env, 3, key=jax.random.PRNGKey(5))
    c = X.evaluation_starts(env, 3, key=jax.random.PRNGKey(6))
    assert np.asarray(a.obs).shape == (3, 14)
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
    assert not np.allclose(np.asarray(a.obs), np.asarray(c.obs))
    assert not np.allclose(np.asarray(a.obs)[0], np.asarray(a.obs)[1])
    calls = []

    class Rec:
        final_info = {"task_order": np.full((2, 3, 7), -1, np.int32),
                      "n_done": np.zeros((2, 3), np.int32)}

    def program(params, policy_key, starts):
        calls.append((params, policy_key, starts))
        return Rec()

    ev = X.make_evaluator(env, None, n_envs=3, n_seeds=2, key=jax.random.PRNGKey(5),
                          program=program)
    assert ev("params").shape == (2, 3, 7)
    (params, policy_key, starts), = calls
    k_starts, k_policy = jax.random.split(jax.random.PRNGKey(5))
    np.testing.assert_array_equal(np.asarray(policy_key), np.asarray(k_policy))
    np.testing.assert_array_equal(np.asarray(starts.obs), np.asarray(
        X.evaluation_starts(env, 3, key=k_starts).obs))
    Rec.final_info["n_done"] = np.ones((2, 3), np.int32)  # disagrees with task_order
    with pytest.raises(RuntimeError, match="inconsistent"):
        ev("params")


def test_run_directory_holds_both_tables(tmp_path):
    """Tables 1/2 and 5/6 share a run directory (and Wavelet-BeT's run) when preset, seeds and
    steps agree; each table's time counts its own chunks."""
    p = X.tiny()
    specs = [X.build_spec(t, p, seeds=(0, 1), dataset=None, n_envs=4, eval_seed=0)
             for t in X.TABLES]
    protocol._check_run_file(tmp_path, specs[0])
    protocol._check_run_file(tmp_path, specs[1])
    doc = json.loads((tmp_path / protocol.RUN_FILE).read_text())
    assert doc["table_ids"] == ["kitchen-t1t2-tiny", "kitchen-t5t6-tiny"]
    assert doc["methods"] == [*X.MAIN_METHODS, *X.ABLATION_METHODS]
    other = X.build_spec(X.TABLES[1], p, seeds=(0, 1), dataset=None, n_envs=4, eval_seed=0,
                         steps=20)
    with pytest.raises(protocol.ProtocolError, match="steps: 10 before, 20 now"):
        protocol._check_run_file(tmp_path, other)
    protocol._Chunk(tmp_path, None, "kitchen-t1t2-tiny").close(None)
    assert protocol._Chunk(tmp_path, None, "kitchen-t5t6-tiny").previous == []
    assert len(protocol._Chunk(tmp_path, None, "kitchen-t1t2-tiny").previous) == 1


def test_tiny_run_end_to_end(tiny_run):
    out, data, _ = tiny_run
    assert data.exists()
    names = [X.METHOD_NAMES[m] for m in X.MAIN_METHODS]
    for stem in ("table1", "table2"):
        md = (out / f"{stem}.md").read_text()
        assert "(paper, reference)" in md and all(n in md for n in names)
        assert "tiny preset: smoke budget" in md
        j = json.loads((out / f"{stem}.json").read_text())
        assert j["std"].startswith("sample std")
        with open(out / f"{stem}.csv") as fh:
            rows = list(csv.DictReader(fh))
        measured = {r["method"] for r in rows if "reference" not in r["method"]
                    and not r["method"].startswith("Demonstrations")}
        assert measured == set(names)
    t1 = {r["method"]: r for r in json.loads((out / "table1.json").read_text())["rows"]}
    for name in names:
        c = t1[name]["cells"]
        assert c["T1"]["n"] == 2 and all(0.0 <= c[f"T{n}"]["mean"] <= 1.0 for n in range(1, 6))
        assert c["T1"]["mean"] >= c["T2"]["mean"] >= c["T5"]["mean"]
    t2 = {r["method"]: r for r in json.loads((out / "table2.json").read_text())["rows"]}
    demo_bits = t2["Demonstrations (ours, 6)"]["cells"][X.ENT_COL]["mean"]
    assert 0.0 < demo_bits <= math.log2(6) + 1e-9
    res = json.loads((out / "results.json").read_text())
    assert res["n_envs"] == 4 and res["seeds"] == [0, 1] and res["shared_starts"]
    assert res["methods"] == list(X.MAIN_METHODS) and res["tables"] == ["kitchen-t1t2-tiny"]
    assert res["demos"]["entropy_bits"] == pytest.approx(demo_bits)
    for m in X.MAIN_METHODS:
        ev = np.load(out / m / f"{X.EVALUATION}.npz")
        assert ev["task_order"].shape == (2, 4, 7) and ev["T1"].shape == (2,)
        doc = json.loads((out / m / f"{X.EVALUATION}.json").read_text())
        assert doc["fingerprint"]["parts"]["settings"]["protocol"] == X.EVAL_PROTOCOL
        assert len(res["per_seed"][m]["T1"]) == 2
        curve = rundir.read_jsonl(out / m / "curves.jsonl")
        assert [r["step"] for r in curve] == [5, 10]
        assert set(X.CURVE_METRICS) <= set(curve[-1]) and len(curve[-1]["T1"]) == 2
    with open(out / "results.csv") as fh:
        assert len(list(csv.DictReader(fh))) == len(X.MAIN_METHODS) * 2
    for png in ("t_bars.png", "task_orders.png", "training_curves.png", protocol.CURVES_PNG):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "status.json").read_text())["finished"]
    # the finished Tables 1/2 decided into the run directory's bundle (tiny: never results/)
    b = out / protocol.BUNDLE_DIR / "kitchen-t1t2-tiny"
    manifest = B.read_manifest(b)
    assert manifest["budget"].startswith("tiny preset: smoke budget: 10 steps per method")
    assert len(manifest["claims"]) == 12 and manifest["recomputable"]
    assert manifest["command"] == ("python -m experiments.kitchen --preset tiny --seeds 2 "
                                   f"--methods bet,vqbet,wavelet_bet --data {data}")
    assert [d.verdict for d in B.recompute_decisions(b)] == [
        c["verdict"] for c in manifest["claims"]]
    md = (b / "table.md").read_text()
    assert "starts shared by both methods resampled jointly" in md
    assert "Demonstrations: our 6 scripted demos" in md and (b / "curves.png").exists()
    assert not (rundir.REPO / "results" / "kitchen-t1t2-tiny").exists()


def test_tiny_run_resume_reuses_and_refuses_stale_work(tiny_run, tmp_path, capsys,
                                                        user_error):
    src, data, argv = tiny_run
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    argv = [*argv[:-4], "--out", str(out), "--data", str(data)]
    capsys.readouterr()
    X.main(argv + ["--resume"])  # finished methods: neither trained nor evaluated again
    text = capsys.readouterr().out
    assert text.count("evaluated before, reusing") == len(X.MAIN_METHODS)
    assert "holds a run: --resume continues it" in user_error(X.main, argv)
    # another dataset: the training does not match its checkpoint -> refused, one line
    err = user_error(X.main, [*argv, "--resume", "--methods", "bet", "--n-demos", "5"])
    assert "training run of other settings" in err and "dataset" in err
    capsys.readouterr()
    # another eval seed: the training is reused (its curve untouched), the evaluation made again
    curve = (out / "bet" / "curves.jsonl").read_bytes()
    X.main([*argv, "--resume", "--methods", "bet", "--eval-seed", "1"])
    text = capsys.readouterr().out
    assert "evaluation not reused: other settings (settings.eval_seed: 0 before, 1 now)" in text
    assert (out / "bet" / "curves.jsonl").read_bytes() == curve
    doc = json.loads((out / "bet" / f"{X.EVALUATION}.json").read_text())
    assert doc["fingerprint"]["parts"]["settings"]["eval_seed"] == 1


def test_eval_command_equals_the_last_curve_point(tiny_run, user_error):
    """`eval --run` on the finished run with the curves' settings (CURVE_SEED, curve_envs):
    from the checkpoints alone, the numbers of the run's last curve point."""
    out, _, _ = tiny_run
    ev_dir = X.eval_command(["--run", str(out), "--methods", "bet,vqbet", "--n-envs", "4",
                             "--eval-seed", str(X.CURVE_SEED)])
    assert ev_dir.parent == out / protocol.EVALS_DIR and (ev_dir / "table1.md").exists()
    assert not (ev_dir / "wavelet_bet").exists()
    for m in ("bet", "vqbet"):
        orders = np.load(ev_dir / m / f"{X.EVALUATION}.npz")["task_order"]
        assert orders.shape == (2, 4, 7)
        point = X.curve_metrics(orders)
        last = rundir.read_jsonl(out / m / "curves.jsonl")[-1]
        for k in X.CURVE_METRICS:
            np.testing.assert_allclose(point[k], last[k], err_msg=f"{m} {k}")
    assert json.loads((out / "status.json").read_text())["finished"]  # the run's own files
    assert "not trained" in user_error(X.main, ["eval", "--run", str(out), "--methods",
                                                 "wavelet_haar"])


def test_chunked_equals_unchained(tiny_run, tmp_path, monkeypatch):
    """A run stopped part-way (at step 5, as its time budget would stop it) and resumed gives
    the unchained run's curve and evaluation; the stopped chunk leaves the curve so far."""
    ref, data, _ = tiny_run
    out = tmp_path / "chunked"
    argv = ["--preset", "tiny", "--seeds", "2", "--out", str(out), "--data", str(data),
            "--methods", "bet"]
    real = protocol.run_table
    monkeypatch.setattr(protocol, "run_table", functools.partial(real, stop_at=5))
    X.main(argv)
    status = json.loads((out / "status.json").read_text())
    assert not status["finished"] and "step 5 of 10" in status["stopped"]
    assert [r["step"] for r in rundir.read_jsonl(out / "bet" / "curves.jsonl")] == [5]
    assert not (out / "bet" / f"{X.EVALUATION}.npz").exists()
    monkeypatch.setattr(protocol, "run_table", real)
    X.main(argv + ["--resume"])
    assert json.loads((out / "status.json").read_text())["finished"]
    assert len(rundir.read_jsonl(out / protocol.CHUNKS_FILE)) == 2
    a = rundir.read_jsonl(out / "bet" / "curves.jsonl")
    b = rundir.read_jsonl(ref / "bet" / "curves.jsonl")
    assert [r["step"] for r in a] == [r["step"] for r in b] == [5, 10]
    for ra, rb in zip(a, b):
        for k in X.CURVE_METRICS:
            assert ra[k] == rb[k], k
    np.testing.assert_array_equal(np.load(out / "bet" / f"{X.EVALUATION}.npz")["task_order"],
                                  np.load(ref / "bet" / f"{X.EVALUATION}.npz")["task_order"])
