"""The train-step profiler: name-stack classification, HLO metadata parsing and a tiny run."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from experiments.bench import profile_train as pt


@pytest.mark.parametrize(
    "name, depth, expected",
    [
        ("jit(f)/vmap()/while/body/closed_call/jvp(WaveletNet)/core/converter_0/conv/"
         "conv_general_dilated", 3,
         ("forward", "WaveletNet/core/converter_0", "conv_general_dilated")),
        ("jit(f)/vmap()/while/body/closed_call/transpose(jvp(TransformerForDiffusion))/"
         "layer_0/fc/dot_general", 2,
         ("backward", "TransformerForDiffusion/layer_0", "dot_general")),
        ("jit(f)/vmap()/while/body/closed_call/jvp(TransformerForDiffusion)/layer_1/Dropout_0/"
         "jit(_bernoulli)/jit(_uniform)/vmap()/while/body/closed_call/shift_left", 5,
         ("forward", "TransformerForDiffusion/layer_1/Dropout_0", "rng")),
        ("jit(f)/vmap()/while/body/closed_call/transpose(jvp(WaveletNet))/core/"
         "analysis_1.analyze/P/layer_0/conv/dot_general", 4,
         ("backward", "WaveletNet/core/analysis_1.analyze/P", "dot_general")),
        ("jit(f)/vmap()/while/body/closed_call/mul", 3, ("other", "(outside modules)", "mul")),
    ],
)
def test_classify(name: str, depth: int, expected: tuple[str, str, str]) -> None:
    assert pt.classify(name, depth) == expected


def test_op_names_reads_instruction_metadata() -> None:
    hlo = "\n".join([
        '  %fusion.3 = f32[8,4]{1,0} fusion(%p0), kind=kLoop, calls=%fc, '
        'metadata={op_name="jit(f)/jvp(M)/dense/add" source_file="x.py" source_line=3}',
        '  ROOT %copy.1 = f32[8]{0} copy(%fusion.3)',
        '  ROOT %dot.2 = f32[8]{0} dot(%a, %b), metadata={op_name="jit(f)/transpose(jvp(M))/d"}',
    ])
    assert pt.op_names(hlo) == {"fusion.3": "jit(f)/jvp(M)/dense/add",
                                "dot.2": "jit(f)/transpose(jvp(M))/d"}


def test_without_command_buffers_replaces_the_flag() -> None:
    assert pt.without_command_buffers("") == pt.NO_COMMAND_BUFFERS
    flags = "--xla_gpu_enable_command_buffer=FUSION --xla_dump_to=/tmp/x"
    assert pt.without_command_buffers(flags) == f"--xla_dump_to=/tmp/x {pt.NO_COMMAND_BUFFERS}"


def test_profile_tiny_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A real traced chunk on CPU: kernel time is found, mostly mapped to modules, saved."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)  # main() sets it; restored afterwards
    pt.main(["--preset", "quick", "--chunk", "1", "--trunks", "MinGPT", "--out", str(tmp_path)])
    row = json.loads((tmp_path / "profile_train.json").read_text())["result"]["rows"][0]
    assert row["name"] == "MinGPT" and row["kernels_per_step"] > 10
    assert row["kernel_ms_per_step"] > 0
    assert set(row["by_pass"]) <= {"forward", "backward", "other"}
    assert row["by_pass"].get("forward", 0) > 0 and row["by_pass"].get("backward", 0) > 0
    assert any(k.startswith("MinGPT") for k in row["by_module"])
    assert abs(sum(row["by_module"].values()) - row["kernel_ms_per_step"]) < 1e-6
    assert "| primitive |" in (tmp_path / "profile_train.md").read_text()
    assert os.environ["XLA_FLAGS"] == pt.NO_COMMAND_BUFFERS
