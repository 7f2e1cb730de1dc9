"""The README's Python snippets run as written (at tiny sizes), and the demo file the training
snippet reads is the one the README's first command (and `collect`) writes."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from wpjax import data

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def _block(marker: str) -> str:
    found = [b for b in BLOCKS if marker in b]
    assert len(found) == 1, f"README: expected one python snippet containing {marker!r}"
    return found[0]


def _shrink(code: str, replacements: dict[str, str]) -> str:
    """`code` with each size replaced; every replaced text must be in the snippet, so that an
    edit of the README that this test no longer covers fails here."""
    for old, new in replacements.items():
        assert old in code, f"README snippet lost {old!r}: update tests/test_readme.py"
        code = code.replace(old, new)
    return code


def test_readme_has_the_snippets_this_file_runs():
    assert len(BLOCKS) == 2, f"README has {len(BLOCKS)} python snippets; this file runs 2"


def test_lifting_snippet_runs_as_written():
    scope: dict = {}
    exec(compile(_block("from wpjax import lifting"), "README.md (lifting)", "exec"), scope)
    np.testing.assert_allclose(np.asarray(scope["x_rec"]), np.asarray(scope["x"]), atol=1e-5)
    assert len(scope["r"].details) == 4


def test_training_snippet_reads_the_file_the_first_command_writes():
    from experiments import pusht

    path = re.search(r'data\.load_npz\("([^"]+)"\)', _block("from wpjax.train")).group(1)
    n_demos = pusht.quick().n_demos
    assert Path(path) == pusht.default_data_path(n_demos, 0).relative_to(REPO)
    assert "python -m experiments.pusht collect" in _block("from wpjax.train")


def test_training_snippet_runs(tmp_path, monkeypatch):
    code = _block("from wpjax.train")
    path = re.search(r'data\.load_npz\("([^"]+)"\)', code).group(1)
    # Demos of the README's shapes (obs (N, 20), action (N, 2)) where the snippet reads them.
    rng = np.random.default_rng(0)
    n_ep, length = 3, 24
    obs = rng.uniform(0, 512, size=(n_ep * length, 20)).astype(np.float32)
    act = rng.uniform(0, 512, size=(n_ep * length, 2)).astype(np.float32)
    monkeypatch.chdir(tmp_path)
    (tmp_path / path).parent.mkdir(parents=True)
    demos = data.EpisodeDataset.create(obs, act, np.arange(1, n_ep + 1) * length)
    data.save_npz(tmp_path / path, demos)
    code = _shrink(code, {
        "TrainConfig.quick()": "TrainConfig(steps=2, batch_size=4, log_every=1, ckpt_every=2)",
        "n_envs=1024,": "n_envs=2, max_steps=3,",
    })
    scope: dict = {}
    exec(compile(code, "README.md (training)", "exec"), scope)
    score = np.asarray(scope["records"].max_reward.mean(axis=1))
    assert score.shape == (3,) and np.all(np.isfinite(score))
    assert (tmp_path / "runs" / "my_run").is_dir()


@pytest.mark.parametrize("experiment", ["pusht", "kitchen"])
def test_collect_writes_where_a_run_reads(experiment, tmp_path, monkeypatch):
    import importlib

    mod = importlib.import_module(f"experiments.{experiment}")
    written = []
    monkeypatch.setattr(mod, "load_or_collect", lambda path, *a, **k: written.append(path))
    monkeypatch.setattr(mod.rundir, "RUNS", tmp_path / "runs")
    mod.main(["collect", "--n-demos", "3"])
    assert written == [mod.default_data_path(3, 0)]
    assert str(written[0]).startswith(str(tmp_path / "runs"))
