"""experiments.common: run dirs, tables, plots, strips/GIFs, CLI flags, run info."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from experiments import common


def test_run_dir_naming_resume_and_out(tmp_path, capsys):
    d1 = common.make_run_dir("pusht", "quick", root=tmp_path)
    assert d1.parent == tmp_path / "pusht" and d1.name.endswith("-quick") and d1.is_dir()
    d2 = common.make_run_dir("pusht", "quick", root=tmp_path, resume=True)
    assert d2 == d1
    d3 = common.make_run_dir("pusht", "paper", root=tmp_path, resume=True)  # none yet: new
    assert d3.name.endswith("-paper")
    d4 = common.make_run_dir("pusht", "quick", out=tmp_path / "mine")
    assert d4 == tmp_path / "mine" and d4.is_dir()
    common.finish(d4)
    assert str(d4.resolve()) in capsys.readouterr().out


def test_table_markdown_csv_json(tmp_path):
    t = common.Table("Push-T (Table 3)", ["success", "score"], note="std over 3 seeds")
    t.add("DP-T", {"success": [0.8, 0.9, 1.0], "score": [0.90, 0.95, 1.0]})
    t.add("DP-Wavelet", {"success": 0.5, "score": "n/a"})
    t.add_reference("DP-Wavelet", {"score": 0.958})
    md = t.to_markdown()
    lines = md.splitlines()
    assert lines[0] == "### Push-T (Table 3)"
    assert lines[2] == "| Method | success | score |"
    assert "| DP-T | 0.900 ± 0.100 | 0.950 ± 0.050 |" in md
    assert "| DP-Wavelet | 0.500 | n/a |" in md
    assert "| *DP-Wavelet (paper, reference)* |  | *0.958* |" in md
    paths = t.save(tmp_path, "table3")
    rows = list(csv.DictReader(paths["csv"].open()))
    assert rows[0]["method"] == "DP-T" and float(rows[0]["success mean"]) == pytest.approx(0.9)
    assert rows[2]["reference"] == "True"
    j = json.loads(paths["json"].read_text())
    assert j["rows"][0]["cells"]["success"]["std"] == pytest.approx(0.1)
    assert j["rows"][2]["reference"] is True
    assert paths["md"].read_text() == md
    with pytest.raises(ValueError, match="unknown columns"):
        t.add("x", {"nope": 1.0})


def _is_png(p):
    return p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_written(tmp_path):
    recs = [{"step": s, "loss": 1.0 / (s + 1), "loss_per_seed": [1.0 / (s + 1)] * 2}
            for s in range(0, 50, 10)]
    (tmp_path / "metrics.jsonl").write_text(
        "\n".join(json.dumps(r) for r in recs) + "\n{cut")
    assert len(common.read_jsonl(tmp_path / "metrics.jsonl")) == 5
    ps = [
        common.plot_training_curves({"a": tmp_path / "metrics.jsonl", "b": recs},
                                    tmp_path / "curves.png"),
        common.plot_histogram({"m1": np.random.default_rng(0).uniform(size=50)},
                              tmp_path / "hist.png"),
        common.plot_bars(["T1", "T2"], {"BeT": ([0.9, 0.7], [0.01, 0.02])}, tmp_path / "bars.png",
                         reference={"BeT": [0.96, 0.84]}),
        common.plot_top_sequences({"BeT": [("btls", 5), ("mk", 2), ("", 1)]},
                                  tmp_path / "top.png"),
        common.plot_sweep(["lr=1e-4", "lr=3e-4"], [0.5, 0.6], [0.1, 0.05], tmp_path / "sw.png"),
    ]
    assert all(p.exists() and _is_png(p) for p in ps)


def _draw(ax, s):
    ax.scatter([s[0]], [0.0])
    ax.set_xlim(-1, 2)


def test_strip_and_gif(tmp_path):
    states = np.linspace(0, 1, 2 * 6).reshape(2, 6, 1)  # (n_record, T, dim)
    p = common.write_strip(states, _draw, tmp_path / "strip.png", episodes=(0, 1), n_frames=4)
    assert _is_png(p)
    g = common.write_gif(states, _draw, tmp_path / "ep.gif", episode=1, fps=5)
    assert g is not None and g.read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_parser_and_run_info():
    import argparse

    ap = argparse.ArgumentParser(parents=[common.parent_parser(default_methods=("a", "b"))])
    a = ap.parse_args(["--seeds", "2", "--methods", "x,y", "--n-envs", "64", "--resume"])
    assert a.seeds == 2 and a.methods == ["x", "y"] and a.n_envs == 64 and a.resume
    b = ap.parse_args([])
    assert b.preset == "quick" and b.methods == ["a", "b"] and b.out is None and b.seeds == 3
    info = common.run_info(t0=0.0)
    assert "cpu" in info["devices"] and info["commit"] and info["wall_s"] > 0
    row = common.benchmark_row("pusht quick", "0.5", info)
    assert row.startswith("| pusht quick | 0.5 |") and row.count("|") == 7
    assert common.save_json  # smoke


def test_collect_command_writes_once_and_refuses_to_overwrite(tmp_path, capsys):
    written = []
    path = common.collect_command(tmp_path / "demos.npz", "unused.npz",
                                  lambda p: (written.append(p), p.write_bytes(b"x")))
    assert written == [tmp_path / "demos.npz"] and path.read_bytes() == b"x"
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="exists; choose another --data"):
        common.collect_command(path, "unused.npz", lambda p: written.append(p))
    assert len(written) == 1


def test_demo_flags_parse_with_defaults():
    import argparse

    p = argparse.ArgumentParser()
    common.add_demo_flags(p, demos="expert", default_data="d.npz", n_demos_help="n",
                          eval_seed_help="e", steps_help="s")
    a = p.parse_args([])
    assert (a.command, a.data, a.n_demos, a.data_seed, a.eval_seed, a.steps, a.max_seconds) == (
        "run", None, None, 0, 0, None, None)
    a = p.parse_args(["collect", "--data", "x.npz", "--max-seconds", "5"])
    assert a.command == "collect" and str(a.data) == "x.npz" and a.max_seconds == 5.0
