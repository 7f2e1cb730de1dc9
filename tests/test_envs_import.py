"""Importing the envs prints nothing: mujoco-mjx's notices about its absent Warp backend are
dropped, any other output of an import passes through."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

import envs

ROOT = Path(__file__).resolve().parents[1]


def test_importing_the_envs_prints_nothing():
    code = "import envs.pusht, envs.kitchen, envs.pusht_expert, envs.kitchen_expert"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    assert out.stdout == "" and out.stderr == "", (out.stdout, out.stderr)


def _module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, body: str) -> str:
    (tmp_path / f"{name}.py").write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


def test_only_the_missing_warp_notices_are_dropped(tmp_path, monkeypatch, capsys):
    name = _module(tmp_path, monkeypatch, "prints_on_import", "\n".join([
        "import warnings",
        "print(\"Failed to import warp: No module named 'warp'\")",
        "print('kept line')",
        "print(\"Failed to import mujoco_warp: No module named 'warp'\")",
        "print('Failed to import mujoco_warp: CUDA driver too old')",  # a Warp that is there
        "warnings.warn('kept warning', UserWarning)",
        "VALUE = 3",
    ]))
    with pytest.warns(UserWarning, match="kept warning"):
        mod = envs.import_filtering_stdout(name)
    assert mod.VALUE == 3
    kept = "kept line\nFailed to import mujoco_warp: CUDA driver too old\n"
    assert capsys.readouterr().out == kept
    # imported before: the same module, nothing printed again
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert envs.import_filtering_stdout(name) is mod
    assert capsys.readouterr().out == ""


def test_output_before_a_failing_import_is_kept(tmp_path, monkeypatch, capsys):
    name = _module(tmp_path, monkeypatch, "fails_on_import", "\n".join([
        "print(\"Failed to import warp: No module named 'warp'\")",
        "print('before the error')",
        "raise RuntimeError('broken module')",
    ]))
    with pytest.raises(RuntimeError, match="broken module"):
        envs.import_filtering_stdout(name)
    assert capsys.readouterr().out == "before the error\n"
