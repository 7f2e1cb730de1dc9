"""experiments.rundir: run directories, status, JSON / CSV / JSON-lines files, run info."""

from __future__ import annotations

import csv
import json

import numpy as np

from experiments import rundir


def test_run_dir_naming_resume_and_out(tmp_path, capsys):
    d1 = rundir.make_run_dir("pusht", "quick", root=tmp_path)
    assert d1.parent == tmp_path / "pusht" and d1.name.endswith("-quick") and d1.is_dir()
    d2 = rundir.make_run_dir("pusht", "quick", root=tmp_path, resume=True)
    assert d2 == d1
    d3 = rundir.make_run_dir("pusht", "paper", root=tmp_path, resume=True)  # none yet: new
    assert d3.name.endswith("-paper")
    d4 = rundir.make_run_dir("pusht", "quick", out=tmp_path / "mine")
    assert d4 == tmp_path / "mine" and d4.is_dir()
    rundir.finish(d4)
    assert str(d4.resolve()) in capsys.readouterr().out


def test_files_status_and_run_info(tmp_path):
    p = rundir.save_json(tmp_path / "a" / "r.json",
                         {"x": np.arange(3), "y": float("nan"), "z": np.float32(0.5)})
    assert rundir.load_json(p) == {"x": [0, 1, 2], "y": None, "z": 0.5}  # NaN -> null
    s = rundir.save_status(tmp_path, finished=False, method="dp_t", step=20)
    assert s.name == "status.json"
    assert json.loads(s.read_text()) == {"finished": False, "method": "dp_t", "step": 20}
    c = rundir.save_csv(tmp_path / "r.csv", [{"a": 1}, {"b": np.float64(2.0), "a": 3}])
    assert list(csv.DictReader(c.open())) == [{"a": "1", "b": ""}, {"a": "3", "b": "2.0"}]
    (tmp_path / "m.jsonl").write_text('{"step": 1}\n{"step": 2}\n{"ste')  # cut by a kill
    assert rundir.read_jsonl(tmp_path / "m.jsonl") == [{"step": 1}, {"step": 2}]
    assert rundir.read_jsonl(tmp_path / "missing.jsonl") == []
    info = rundir.run_info(t0=0.0, mesh="1x1")
    assert "cpu" in info["devices"] and info["commit"] and info["wall_s"] > 0
    assert info["mesh"] == "1x1"
