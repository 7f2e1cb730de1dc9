"""experiments.tables: cells from per-seed values, Markdown / CSV / JSON tables."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from experiments.tables import Cell, Table, cell
from wpjax import stats


def test_table_markdown_csv_json(tmp_path):
    t = Table("Push-T (Table 3)", ["success", "score"], note="std over 3 seeds")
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


def test_cell_is_stats_mean_std_over_seeds():
    values = np.array([0.2, 0.5, 0.9, 0.4])
    mean, std = stats.mean_std(values)
    c = cell(values)
    assert (c.mean, c.std, c.n) == (float(mean), float(std), 4)
    assert c.std == pytest.approx(np.std(values, ddof=1))  # the sample std, as every table says
    assert cell([0.7]).std == 0.0 and cell([0.7]).n == 1  # one seed: std 0, not NaN
    assert cell(0.25) == Cell(mean=0.25) and cell(None).format(3) == "–"
    assert cell("n/a").format(3) == "n/a" and cell(c) is c
    assert Cell(mean=float("nan"), std=0.1).format(2) == "–"
    with pytest.raises(ValueError, match="at least one seed"):
        cell([])
