"""The eval profiler: shared name-stack helpers, part/module rows, a tiny traced rollout."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments.bench import profile_eval as pe
from experiments.bench import profiling

_POLICY = ("jit(run)/while/body/closed_call/policy/vmap()/while/body/closed_call/"
           "TransformerForDiffusion/layer_3/self_attn/query/dot_general")


@pytest.mark.parametrize(
    "name, depth, merge, expected",
    [
        (_POLICY, 3, True, ("TransformerForDiffusion/layer_*/self_attn", "dot_general")),
        (_POLICY, 2, False, ("TransformerForDiffusion/layer_3", "dot_general")),
        ("jit(f)/transpose(jvp(WaveletNet))/core/analysis_2.analyze/P/mul", 3, True,
         ("WaveletNet/core/analysis_*.analyze", "mul")),
        ("jit(run)/while/body/closed_call/policy/vmap(jit(_normal))/erf_inv", 3, True,
         ("(outside modules)", "rng")),
    ],
)
def test_module_path(name: str, depth: int, merge: bool, expected: tuple[str, str]) -> None:
    assert profiling.module_path(name, depth, merge_indices=merge) == expected


@pytest.mark.parametrize(
    "name, expected",
    [
        (_POLICY, {"part": "policy", "module": "TransformerForDiffusion/layer_*/self_attn",
                   "primitive": "dot_general"}),
        ("jit(run)/while/body/closed_call/policy/vmap()/while/body/closed_call/sqrt",
         {"part": "policy", "module": "(sampler)", "primitive": "sqrt"}),
        ("jit(run)/while/body/closed_call/while/body/closed_call/env/vmap()/while/body/"
         "closed_call/forward/solve/while/body/mul",
         {"part": "env", "module": "env/forward/solve", "primitive": "mul"}),
        ("jit(run)/while/body/closed_call/while/body/closed_call/env/eval_jaxpr/forward/"
         "fwd_position/gather",
         {"part": "env", "module": "env/forward/fwd_position", "primitive": "gather"}),
        ("jit(run)/while/body/closed_call/while/body/closed_call/env/vmap()/slice",
         {"part": "env", "module": "env/(env step)", "primitive": "slice"}),
        ("jit(run)/vmap(forward)/solve/while/body/mul",
         {"part": "other", "module": "(reset, bookkeeping)", "primitive": "mul"}),
        (None, {"part": "other", "module": "(no metadata)", "primitive": "copy"}),
    ],
)
def test_rollout_keys(name: str | None, expected: dict[str, str]) -> None:
    assert pe.rollout_keys(name, "copy.12", depth=3) == expected


def test_breakdown_sums_and_scales() -> None:
    events = [("a.1", 1.0), ("b.2", 2.0), ("copy.3", 0.5)]
    names = {"a.1": "x/A/m/dot_general", "b.2": "x/A/n/add"}

    def keys(name, op):
        return {"prim": name.rsplit("/", 1)[-1] if name else op.split(".")[0]}

    b = profiling.breakdown(events, names, keys, scale=10.0)
    assert b["kernel"] == 35.0 and b["kernels"] == 3 and b["unmapped"] == 5.0
    assert b["by_prim"] == {"add": 20.0, "dot_general": 10.0, "copy": 5.0}
    assert list(b["by_prim"]) == ["add", "dot_general", "copy"]  # most first


def test_profile_eval_tiny_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A real traced rollout on CPU: both parts found, the layers and MJX's solve named."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)  # run() sets it; restored afterwards
    pe.main(["--preset", "quick", "--n-envs", "8", "--env-steps", "8", "--out", str(tmp_path)])
    row = json.loads((tmp_path / "profile_eval.json").read_text())["result"]["rows"][0]
    assert row["n_envs"] == 8 and row["sampler"] == "ddim-10"
    assert row["by_part"]["policy"] > 0 and row["by_part"]["env"] > 0
    assert set(row["by_part"]) <= {"policy", "env", "other"}
    assert "TransformerForDiffusion/layer_*/self_attn" in row["by_module"]
    assert "env/forward/solve" in row["by_module"]
    for table in ("part", "module", "primitive"):
        assert abs(sum(row[f"by_{table}"].values()) - row["kernel_ms_per_step"]) < 1e-6
    assert "| part |" in (tmp_path / "profile_eval.md").read_text()
