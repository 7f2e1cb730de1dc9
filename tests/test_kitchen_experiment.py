"""experiments.kitchen: table math from known task orders, presets, and a tiny end-to-end run."""

import csv
import json
import math

import numpy as np
import pytest

from experiments import kitchen as X
from wpjax.nn import WaveletConfig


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
    with pytest.raises(ValueError, match="orders"):
        X.seed_metrics(s0)


def test_tables_math_and_reference_rows(tmp_path):
    s0 = _orders([[5, 6, 0, 2]] * 3 + [[]])  # T1..T4 = 0.75
    s1 = _orders([[5, 6, 0, 2]] * 1 + [[]] * 3)  # T1..T4 = 0.25
    res = {m: X.seed_metrics(np.stack([s0, s1])) for m in X.MAIN_METHODS + X.ABLATION_METHODS}
    tables = X.make_tables(res, demo_bits=2.9, n_demos=566, n_envs=4, n_seeds=2, preset="t")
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
    q = X.quick()
    assert q.train_config("bet", 10).steps == q.train.steps and q.n_eval_envs == 64
    with pytest.raises(ValueError, match="method"):
        X.ablation_config(wav, "bet")
    with pytest.raises(TypeError, match="WaveletConfig"):
        X.ablation_config(p.policy_config("bet"), "wavelet_haar")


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


def dataclass_equal_except(a, b, field):
    import dataclasses

    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    da.pop(field)
    db.pop(field)
    return da == db


def test_help_lists_every_flag(capsys):
    with pytest.raises(SystemExit):
        X.main(["--help"])
    out = capsys.readouterr().out
    for flag in ("--seeds", "--preset", "--methods", "--out", "--resume", "--n-envs",
                 "--ablation", "--data", "--n-demos", "--data-seed", "--eval-seed", "--steps",
                 "--max-seconds", "NOT the Franka"):
        assert flag in out


def test_tiny_run_end_to_end(tmp_path, capsys):
    # the two algorithms (VQ-BeT; BeT, here with the wavelet trunk): BeT with MinGPT is
    # wavelet_bet's code path with another trunk (tests/test_algos.py trains both trunks)
    methods = ("vqbet", "wavelet_bet")
    out, data = tmp_path / "run", tmp_path / "demos.npz"
    argv = ["--preset", "tiny", "--seeds", "2", "--n-envs", "4", "--out", str(out),
            "--data", str(data), "--methods", ",".join(methods)]
    X.main(argv)
    assert data.exists()
    names = [X.METHOD_NAMES[m] for m in methods]
    for stem in ("table1", "table2"):
        md = (out / f"{stem}.md").read_text()
        assert "(paper, reference)" in md and all(n in md for n in names)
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
    assert res["n_envs"] == 4 and res["seeds"] == [0, 1] and res["methods"] == list(methods)
    assert res["demos"]["entropy_bits"] == pytest.approx(demo_bits)
    for m in methods:
        z = np.load(out / m / "task_orders.npz")
        assert z["task_order"].shape == (2, 4, 7)
        assert len(res["per_seed"][m]["T1"]) == 2
        assert (out / m / "metrics.jsonl").exists()
    with open(out / "results.csv") as fh:
        assert len(list(csv.DictReader(fh))) == len(methods) * 2
    for png in ("t_bars.png", "task_orders.png", "training_curves.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "status.json").read_text()) == {"finished": True}
    # resume: finished methods are not retrained, their evaluations are reused
    capsys.readouterr()
    X.main(argv + ["--resume"])
    assert capsys.readouterr().out.count("evaluated before, reusing") == len(methods)
