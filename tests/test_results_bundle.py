"""experiments.claims, experiments.bundle and experiments.report: the paper's claims, result
bundles and RESULTS.md, on tiny synthetic results (round trip, size limit, empty folder)."""

from __future__ import annotations

import json
import re

import jax
import numpy as np
import pytest

from envs import kitchen_tasks
from experiments import bundle as B
from experiments import claims as C
from experiments import report as R
from wpjax import stats

PUSHT_NAMES = {"dp_t": "DP-Transformer", "dp_wavelet": "DP-Wavelet"}
KITCHEN_NAMES = {"bet": "BeT", "vqbet": "VQ-BeT", "wavelet_bet": "Wavelet-BeT (ours)"}
RUN = dict(command="python -m experiments.pusht --preset tiny", commit="0123abc",
           device="1 x cpu (cpu)", date="2026-12-20 10:00:00", preset="tiny",
           budget="tiny preset: 10 steps, 3 seeds, 40+4 rollouts per seed; smoke budget")


# ----------------------------------------------------------------------------- claims


def test_claims_carry_the_papers_numbers():
    """Two independent transcriptions of the tex: claims.PAPER and the experiments' tables."""
    from experiments import kitchen, pusht

    for m, (mean, std) in pusht.PAPER.items():
        assert C.PAPER["Table 3"][m]["score"] == C.PaperValue(mean, std)
    for m, rows in kitchen.PAPER_T.items():
        table = {"wavelet_noncausal": "Table 5", "wavelet_haar": "Table 6",
                 "wavelet_db2": "Table 6"}.get(m, "Table 1")
        for t, (mean, std) in zip(C.T_METRICS, rows):
            assert C.PAPER[table][m][t] == C.PaperValue(mean, std), (m, t)
    for m, (mean, std) in kitchen.PAPER_ENTROPY.items():
        assert C.PAPER["Table 2"][m]["entropy_bits"] == C.PaperValue(mean, std)
    assert C.PAPER_DEMO_ENTROPY_BITS == kitchen.PAPER_DEMO_ENTROPY
    for c in C.CLAIMS:
        names = pusht.METHOD_NAMES if c.experiment == "pusht" else kitchen.METHOD_NAMES
        assert {c.method_a, c.method_b} <= set(names), c.claim_id
        assert c.paper_a == C.PAPER[c.paper_table][c.method_a][c.metric]
    assert len({c.claim_id for c in C.CLAIMS}) == len(C.CLAIMS)


def test_claims_read_from_the_text():
    t1 = {(c.metric, c.method_b): c for c in C.CLAIMS if c.paper_table == "Table 1"}
    assert len(t1) == 10
    for b in ("bet", "vqbet"):
        for t in ("T1", "T2", "T3"):  # "very similar": non-inferiority
            assert (t1[t, b].kind, t1[t, b].margin) == (">=", C.NON_INFERIORITY_MARGIN)
        for t in ("T4", "T5"):  # "a noticeable improvement"
            assert (t1[t, b].kind, t1[t, b].margin) == (">", 0.0)
    assert {c.method_b for c in C.CLAIMS if c.paper_table == "Table 6"} == {
        "wavelet_haar", "wavelet_db2"}
    assert [c.metric for c in C.claims_for("pusht")] == ["score", "protocol_score"]
    main = C.claims_for("kitchen", ["bet", "vqbet", "wavelet_bet"])
    assert {c.paper_table for c in main} == {"Table 1", "Table 2"} and len(main) == 12
    assert len(C.claims_for("kitchen")) == 27
    assert C.claims_for("kitchen", ["bet"]) == ()
    c = C.claims_for("kitchen")[0]
    assert c.text(KITCHEN_NAMES) == "Wavelet-BeT (ours) ≥ BeT on T1 (margin 0.05)"
    assert c.statistic == "mean" and C.statistic_of("entropy_bits") == "entropy"
    with pytest.raises(ValueError, match="margin must be > 0"):
        C.Claim("x", "kitchen", "Table 1", "T1", "a", "b", ">=", 0.0, c.paper_a, c.paper_b, "")
    with pytest.raises(ValueError, match="experiment must be one of"):
        C.claims_for("carla")


def test_outcome_helpers_match_the_experiments_metrics():
    rng = np.random.default_rng(0)
    orders = np.full((2, 30, 7), -1)
    for s in range(2):
        for j in range(30):
            n = rng.integers(0, 6)
            orders[s, j, :n] = rng.permutation(7)[:n]
    out = C.kitchen_outcomes(orders)
    for s in range(2):
        km = kitchen_tasks.task_metrics(orders[s])
        for n in range(1, 6):
            assert out[f"T{n}"][s].mean() == km[f"P{n}"]
        ent = stats.per_seed_statistic(out["entropy_bits"], statistic="entropy")[s]
        assert abs(ent - km["entropy_bits"]) < 1e-12
    r = rng.uniform(size=(3, 12))
    p = C.pusht_outcomes(r, r > 0.9, n_random=10)
    assert p["score"].shape == (3, 10) and p["protocol_success"].shape == (3, 2)
    np.testing.assert_array_equal(p["protocol_score"], r[:, 10:])
    with pytest.raises(ValueError, match="n_random"):
        C.pusht_outcomes(r, r > 0.9, n_random=13)


# ----------------------------------------------------------------------------- bundles


def _gif(path):
    from PIL import Image

    frames = [Image.new("P", (16, 16), c) for c in range(3)]
    frames[0].save(path, save_all=True, append_images=frames[1:])
    return path


def _pusht(results, *, key=0, shift=0.2, **kw):
    rng = np.random.default_rng(1)
    base = rng.uniform(0, 0.7, (1, 44))  # shared starts: easy and hard ones
    reward = {"dp_t": base + rng.normal(0, 0.02, (3, 44)),
              "dp_wavelet": base + shift + rng.normal(0, 0.02, (3, 44))}
    outcomes = {m: C.pusht_outcomes(np.clip(r, 0, 1), r > 0.6, n_random=40)
                for m, r in reward.items()}
    curves = {"score": {m: {"steps": [5, 10], "values": rng.uniform(size=(3, 2))}
                        for m in reward}}
    args = dict(table_id="pusht-tiny", title="Push-T, Table 3 (tiny)", experiment="pusht",
                claims=C.claims_for("pusht"), outcomes=outcomes, method_names=PUSHT_NAMES,
                key=jax.random.key(key), shared_starts=True, curves=curves, n_boot=200, **RUN)
    args.update(kw)
    return B.write_bundle(results, **args)


def _kitchen(results, tmp_path):
    rng = np.random.default_rng(2)
    outcomes = {}
    for i, m in enumerate(KITCHEN_NAMES):
        orders = np.full((3, 25, 7), -1)
        for s in range(3):
            for j in range(25):
                n = min(5, rng.poisson(1.5 + i))
                orders[s, j, :n] = rng.permutation(7)[:n]
        outcomes[m] = C.kitchen_outcomes(orders)
    return B.write_bundle(
        results, table_id="kitchen-tiny", title="Kitchen, Tables 1 and 2 (tiny)",
        experiment="kitchen", claims=C.claims_for("kitchen", KITCHEN_NAMES),
        outcomes=outcomes, method_names=KITCHEN_NAMES, key=jax.random.key(3),
        shared_starts=False, per_seed={m: {"distinct orders": [4, 5, 6]} for m in outcomes},
        gif=_gif(tmp_path / "roll.gif"), n_boot=200,
        **{**RUN, "command": "python -m experiments.kitchen --preset tiny"})


def _section(text: str, table_id: str) -> str:
    start = text.index(f'<a id="{table_id}"></a>')
    end = text.find('<a id="', start + 1)
    return text[start:] if end < 0 else text[start:end]


def _decision_rows(section: str) -> list[list[str]]:
    """The decisions table of one RESULTS.md section, parsed back into cells."""
    lines = section[section.index("### Decisions"):].split("\n")
    rows = [ln for ln in lines if ln.startswith("| ")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in rows[2:]]


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bundles")
    results = tmp / "results"
    return results, _pusht(results), _kitchen(results, tmp)


def test_bundle_files_and_round_trip_through_results_md(bundles):
    results, pusht_dir, kitchen_dir = bundles
    assert sorted(p.name for p in pusht_dir.iterdir()) == [
        "curves.png", "manifest.json", "per_seed.json", "table.md"]
    assert (kitchen_dir / "rollout.gif").read_bytes()[:3] == b"GIF"
    assert not (kitchen_dir / "curves.png").exists()
    man = B.read_manifest(pusht_dir)
    assert (man["commit"], man["preset"], man["budget"]) == (RUN["commit"], "tiny", RUN["budget"])
    # a +0.2 shift on shared starts: both Push-T claims reproduced
    assert [c["verdict"] for c in man["claims"]] == [stats.REPRODUCED] * 2
    assert man["files"]["curves.png"] == (pusht_dir / "curves.png").stat().st_size
    # per_seed.json: per-seed means of the stored outcomes; the decisions recompute exactly
    doc = json.loads((pusht_dir / "per_seed.json").read_text())
    for m in PUSHT_NAMES:
        np.testing.assert_allclose(doc["methods"][m]["per_seed"]["score"],
                                   np.mean(doc["outcomes"][m]["score"], axis=1), rtol=1e-6)
    for bdir in (pusht_dir, kitchen_dir):
        claims = B.read_manifest(bdir)["claims"]
        again = B.recompute_decisions(bdir)
        assert [(d.difference, d.lo, d.hi, d.verdict) for d in again] == [
            (c["difference"], c["lo"], c["hi"], c["verdict"]) for c in claims]
    # table.md: the paper's numbers only in reference rows, the decisions table, the note
    table = (pusht_dir / "table.md").read_text()
    assert C.REFERENCE_NOTES["pusht"] in table
    assert "| DP-Wavelet [paper, reference] | 3 | 0.958 ± 0.016 |" in table

    out = results.parent / "RESULTS.md"
    assert R.main(["--results", str(results), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.index('<a id="kitchen-tiny">') < text.index('<a id="pusht-tiny">')  # sorted
    assert "references only" in text
    for bdir in (pusht_dir, kitchen_dir):
        m = B.read_manifest(bdir)
        sec = _section(text, m["table_id"])
        assert f"`{m['command']}`" in sec and m["commit"] in sec and m["date"] in sec
        rows = _decision_rows(sec)
        assert [r[0] for r in rows] == [c["text"] for c in m["claims"]]
        assert [r[6] for r in rows] == [c["verdict"] for c in m["claims"]]
        assert [r[5] for r in rows] == [
            f"[{B.format_number(c['lo'])}, {B.format_number(c['hi'])}]" for c in m["claims"]]
    pusht_sec = _section(text, "pusht-tiny")
    assert "![learning curves" in pusht_sec and "(results/pusht-tiny/curves.png)" in pusht_sec
    assert "(results/kitchen-tiny/rollout.gif)" in _section(text, "kitchen-tiny")
    assert "- Reproduced (2): DP-Wavelet > DP-Transformer on score, protocol_score." in pusht_sec
    # --check: up to date; stale after a bundle changes; deterministic when rewritten
    assert R.main(["--results", str(results), "--out", str(out), "--check"]) == 0
    assert R.render(results, out) == text
    out.write_text(text.replace("reproduced", "refuted", 1))
    assert R.main(["--results", str(results), "--out", str(out), "--check"]) == 1


def test_rewriting_a_bundle_is_deterministic_and_replaces_it(tmp_path):
    results = tmp_path / "results"
    first = _pusht(results)
    files = {p.name: p.read_bytes() for p in first.iterdir()}
    again = _pusht(results)
    assert {p.name: p.read_bytes() for p in again.iterdir()} == files
    out = tmp_path / "RESULTS.md"
    R.main(["--results", str(results), "--out", str(out)])
    _pusht(results, shift=-0.2)  # now DP-Wavelet is worse: refuted, and RESULTS.md is stale
    assert [c["verdict"] for c in B.read_manifest(first)["claims"]] == [stats.REFUTED] * 2
    assert R.main(["--results", str(results), "--out", str(out), "--check"]) == 1
    assert sorted(p.name for p in results.iterdir()) == ["pusht-tiny"]


def test_bundle_size_limit_leaves_nothing_behind(tmp_path):
    results = tmp_path / "results"
    old = _pusht(results)
    before = (old / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match="over the limit of 20000"):
        _pusht(results, key=7, max_bytes=20_000)
    assert sorted(p.name for p in results.iterdir()) == ["pusht-tiny"]  # no partial folder
    assert (old / "manifest.json").read_bytes() == before  # the old bundle stays
    assert B.MAX_BUNDLE_BYTES == 2_000_000


def test_large_outcomes_are_summarised(tmp_path, monkeypatch):
    monkeypatch.setattr(B, "MAX_OUTCOME_BYTES", 100)
    d = _pusht(tmp_path / "results")
    doc = json.loads((d / "per_seed.json").read_text())
    assert "outcomes" not in doc and "over 100" in doc["outcomes_omitted"]
    assert B.read_manifest(d)["recomputable"] is False
    with pytest.raises(ValueError, match="cannot be recomputed"):
        B.recompute_decisions(d)


def test_bundle_input_errors(tmp_path):
    results = tmp_path / "results"
    with pytest.raises(ValueError, match="table_id must match"):
        _pusht(results, table_id="../x")
    with pytest.raises(ValueError, match="commit must be a non-empty string"):
        _pusht(results, commit="")
    with pytest.raises(ValueError, match=r"outcomes\['wavelet_bet'\]\['T1'\] is missing"):
        _pusht(results, experiment="kitchen", claims=C.claims_for("kitchen")[:1])
    with pytest.raises(ValueError, match="belong to another experiment"):
        _pusht(results, claims=C.claims_for("kitchen")[:1])
    bad = tmp_path / "x.gif"
    bad.write_bytes(b"not a gif")
    with pytest.raises(ValueError, match="is not a GIF"):
        _pusht(results, gif=bad)
    with pytest.raises(ValueError, match=r"curves\['score'\]\['dp_t'\]\['values'\]"):
        _pusht(results, curves={"score": {"dp_t": {"steps": [1, 2], "values": [[0.1]]}}})
    assert not results.exists() or not any(results.iterdir())


def test_report_on_an_empty_or_missing_folder(tmp_path, capsys):
    results = tmp_path / "results"
    results.mkdir()
    out = tmp_path / "RESULTS.md"
    assert R.main(["--results", str(results), "--out", str(out), "--check"]) == 1  # no file
    assert R.main(["--results", str(results), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# Results") and "No result bundles under `results/` yet" in text
    assert R.main(["--results", str(results), "--out", str(out), "--check"]) == 0
    assert R.main(["--results", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "no folder" in capsys.readouterr().err
    (results / "stray").mkdir()
    assert R.main(["--results", str(results), "--out", str(out)]) == 2
    assert "no manifest" in capsys.readouterr().err
    help_text = R.build_parser().format_help()
    assert all(f in help_text for f in ("--results", "--out", "--check"))
    assert re.search(r"exit 1 when --out differs", help_text)


def test_the_committed_results_md_is_the_one_the_committed_bundles_give(monkeypatch):
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    if not (repo / "results").is_dir():
        pytest.skip("no committed results/")
    monkeypatch.chdir(repo)
    assert R.main(["--results", "results", "--out", "RESULTS.md", "--check"]) == 0
