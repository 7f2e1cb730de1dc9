"""Smoke tests of the comparison benchmarks (official PyTorch code, original Push-T env).

Both scripts must import and print `--help` without their optional dependencies; the tiny
runs need torch + the git-ignored `.official/` checkout, or gym-pusht, and skip otherwise.
Runs go through subprocesses: the official code claims top-level names (`models`, `utils`).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
HAS_TORCH = importlib.util.find_spec("torch") is not None
HAS_PUSHT = importlib.util.find_spec("gym_pusht") is not None
HAS_OFFICIAL = (REPO / ".official/Wavelet_Policy/kitchen_carla").is_dir() and (
    REPO / ".official/diffusion_policy/diffusion_policy").is_dir()


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "SDL_VIDEODRIVER": "dummy"}
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("module", ["experiments.bench.official", "experiments.bench.original_env"])
def test_help(module: str) -> None:
    r = _run("-m", module, "--help")
    assert r.returncode == 0, r.stderr
    assert "--out" in r.stdout


def test_bench_torch_imports_without_torch() -> None:
    code = ("import sys; sys.modules['torch'] = None\n"
            "import experiments.bench.official as b\n"
            "assert b.torch is None\n"
            "b.parser().parse_args(['--help'])\n")
    r = _run("-c", code)
    assert r.returncode == 0, r.stderr
    assert "--also-wpjax" in r.stdout
    r = _run("-c", "import sys; sys.modules['torch'] = None\n"
                   "import experiments.bench.official as b; b.main(['--preset', 'quick'])")
    assert r.returncode != 0 and "PyTorch is not importable" in r.stderr


def test_bench_torch_markdown_ratios() -> None:
    from experiments.bench.official import to_markdown

    rows = [
        {"group": "BeT kitchen", "name": "MinGPT", "impl": "torch-eager", "batch": 64,
         "params": 1.1e6, "ms_per_step": 10.0, "samples_per_s": 6400.0},
        {"group": "BeT kitchen", "name": "WaveletNet", "impl": "torch-eager", "batch": 64,
         "params": 3.8e6, "ms_per_step": 20.0, "samples_per_s": 3200.0},
        {"group": "BeT kitchen", "name": "WaveletNet", "impl": "torch-compile", "batch": 64,
         "error": "BackendCompilerFailed: boom", "samples_per_s": None, "ms_per_step": None},
        {"group": "DP Push-T", "name": "DP-Wavelet-4h", "impl": "torch-eager", "batch": 256,
         "params": 28e6, "ms_per_step": 50.0, "samples_per_s": 5120.0},
        {"group": "BeT kitchen", "name": "WaveletNet", "impl": "wpjax", "batch": 64,
         "params": 3.8e6, "ms_per_step": 5.0, "samples_per_s": 12800.0},
        {"group": "DP Push-T", "name": "DP-Wavelet", "impl": "wpjax", "batch": 256,
         "params": 28e6, "ms_per_step": 12.5, "samples_per_s": 20480.0},
    ]
    md = to_markdown({"rows": rows, "torch_device": "cpu:x", "torch": "2", "jax_device": "cpu"})
    assert "| BeT kitchen | WaveletNet [torch-eager] | 3.80 | 64 | 20.00 | 3200 | 0.50x |" in md
    assert "failed: BackendCompilerFailed" in md
    assert "| BeT kitchen | WaveletNet | 64 | torch-eager | 3200 | 12800 | 4.00x |" in md
    assert "| DP Push-T | DP-Wavelet-4h | 256 | torch-eager | 5120 | 20480 | 4.00x |" in md


@pytest.mark.skipif(not HAS_TORCH, reason="torch not installed (optional: pip install torch)")
def test_ddpm_standin_matches_wpjax_schedule() -> None:
    from experiments.bench.official import _DDPMStandIn
    from wpjax.algos.diffusion import squaredcos_cap_v2

    ours = np.cumprod(1.0 - squaredcos_cap_v2(100))
    np.testing.assert_allclose(_DDPMStandIn(100).alphas_cumprod.numpy(), ours, rtol=1e-4)


@pytest.mark.skipif(not HAS_TORCH, reason="torch not installed (optional: pip install torch)")
@pytest.mark.skipif(not HAS_OFFICIAL, reason=".official/ (git-ignored official code) not "
                    "present; see docs/performance.md")
def test_bench_torch_tiny_run(tmp_path: Path) -> None:
    r = _run("-m", "experiments.bench.official", "--preset", "quick", "--device", "cpu",
             "--impls", "eager", "--timed-steps", "2", "--warmup", "1", "--threads", "1",
             "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads((tmp_path / "bench_torch.json").read_text())
    names = {row["name"] for row in res["rows"]}
    assert names == {"MinGPT", "WaveletNet", "DP-T", "DP-Wavelet", "DP-Wavelet-4h"}
    for row in res["rows"]:
        assert "error" not in row, row
        assert row["samples_per_s"] > 0 and np.isfinite(row["final_loss"])
    assert (tmp_path / "bench_torch.md").read_text().startswith("Device cpu:")


def test_heuristic_policy_is_deterministic_and_in_bounds() -> None:
    from experiments.bench.original_env import heuristic_action

    obs = np.array([100.0, 400.0, 300.0, 300.0, 0.3])
    a = heuristic_action(obs, "state")
    assert a.shape == (2,) and np.all((a >= 0) & (a <= 512))
    np.testing.assert_array_equal(a, heuristic_action(obs.copy(), "state"))
    kp = {"environment_state": np.tile([300.0, 300.0], 8), "agent_pos": np.array([100.0, 400.0])}
    np.testing.assert_allclose(heuristic_action(kp, "environment_state_agent_pos"), a)


@pytest.mark.skipif(not HAS_PUSHT, reason="gym-pusht not installed (optional: pip install "
                    "gym-pusht)")
def test_bench_pusht_original_tiny_run(tmp_path: Path) -> None:
    r = _run("-m", "experiments.bench.original_env", "--processes", "1", "--episodes", "1",
             "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads((tmp_path / "bench_pusht_original.json").read_text())
    assert [row["policy"] for row in res["rows"]] == ["random", "heuristic"]
    for row in res["rows"]:
        assert row["env_steps"] >= 1 and row["env_steps_per_s"] > 0


@pytest.mark.skipif(not HAS_PUSHT, reason="gym-pusht not installed (optional: pip install "
                    "gym-pusht)")
def test_bench_pusht_original_with_dp_policy_in_the_loop(tmp_path: Path) -> None:
    r = _run("-m", "experiments.bench.original_env", "--policies", "--samplers", "ddim-2",
             "--dp-envs", "2", "--dp-env-steps", "8", "--preset", "quick", "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    (row,) = json.loads((tmp_path / "bench_pusht_original.json").read_text())["rows"]
    assert row["policy"] == "DP-T quick ddim-2" and row["processes"] == 2
    # one warm-up call, then ceil(8 / n_action_steps) timed calls of n_action_steps env steps
    assert row["env_steps"] % 2 == 0 and row["env_steps"] >= 16
    assert 0 < row["policy_share"] < 1 and row["env_steps_per_s"] > 0
    md = (tmp_path / "bench_pusht_original.md").read_text()
    assert "With a diffusion policy in the loop" in md and "| policy | obs |" not in md


def test_bench_torch_merges_bench_train_json(tmp_path: Path) -> None:
    torch_json = {"torch_device": "cuda:H", "torch": "2.11", "rows": [
        {"group": "BeT kitchen", "name": "MinGPT", "impl": "torch-eager", "batch": 64,
         "params": 1.1e6, "ms_per_step": 10.0, "samples_per_s": 6400.0}]}
    train_json = {"device": "gpu:H", "rows": [
        {"group": "BeT kitchen", "name": "MinGPT", "batch": 64, "params": 1.1e6,
         "ms_per_step": 2.0, "samples_per_s": 32000.0, "compile_s": 1.0, "final_loss": 1.0}]}
    (tmp_path / "a.json").write_text(json.dumps(torch_json))
    (tmp_path / "b.json").write_text(json.dumps(train_json))
    out = tmp_path / "merged"
    r = _run("-m", "experiments.bench.official", "--merge", str(tmp_path / "a.json"),
             str(tmp_path / "b.json"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "| BeT kitchen | MinGPT | 64 | torch-eager | 6400 | 32000 | 5.00x |" in r.stdout
    assert "merged runs" in r.stdout
    assert json.loads((out / "bench_torch.json").read_text())["jax_device"] == "gpu:H"
