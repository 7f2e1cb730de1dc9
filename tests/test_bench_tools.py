"""The benchmark tools' CLIs: flags parse, tiny runs write a table and JSON, tables render."""

import json

import numpy as np
import pytest

from experiments.bench import eval as bench_eval
from experiments.bench import lifting as bench_lifting
from experiments.bench import policy as bench_policy
from experiments.bench import train as bench_train


@pytest.mark.parametrize("module", [bench_lifting, bench_train, bench_eval, bench_policy])
def test_help_explains_every_flag(module, capsys):
    with pytest.raises(SystemExit) as e:
        module.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "--out" in text and "--repeats" in text


def test_tiny_lifting_benchmark_writes_outputs(tmp_path):
    bench_lifting.main(["--batch", "2", "--time", "64", "--channels", "2", "--repeats", "2",
                        "--wavelets", "haar", "db2", "--out", str(tmp_path)])
    md = (tmp_path / "bench_lifting.md").read_text()
    assert "| haar | periodization |" in md and "| db2 | causal |" in md
    saved = json.loads((tmp_path / "bench_lifting.json").read_text())
    rows = saved["result"][1:]
    assert all(r["max_err"] < 1e-5 for r in rows)
    assert saved["run"]["commit"]
    assert rows[0]["speedup_vs_pywt"] is not None  # pywt ran in the same process
    # jaxwt (a dev dependency) ran for Haar and db2 periodization only, and reconstructs
    timed = [r for r in rows if r["jaxwt_ms"] is not None]
    assert [(r["wavelet"], r["mode"]) for r in timed] == [("haar", "periodization"),
                                                          ("db2", "periodization")]
    assert all(r["jaxwt_max_err"] < 1e-5 and r["speedup_vs_jaxwt"] > 0 for r in timed)
    assert "| jaxwt ms |" in md


def test_lifting_device_loop_chains_the_passes(tmp_path):
    """`--loop K` runs K passes, each on the last one's output (nothing hoisted or skipped)."""
    import jax.numpy as jnp

    x = jnp.arange(6.0)
    assert bench_lifting._chained(lambda y: 2 * y + 1, 3)(x).tolist() == (8 * x + 7).tolist()
    assert bench_lifting._chained(jnp.negative, 0)(x).tolist() == (-x).tolist()
    bench_lifting.main(["--batch", "2", "--time", "32", "--channels", "2", "--repeats", "2",
                        "--wavelets", "haar", "--modes", "causal", "--no-pywt", "--no-jaxwt",
                        "--loop", "3", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "bench_lifting.json").read_text())
    head, row = saved["result"]
    assert head["timer"] == "device loop of 3"
    assert row["max_err"] < 1e-5 and row["analyze_ms"] > 0 and row["synthesize_ms"] > 0
    assert "by device loop of 3" in (tmp_path / "bench_lifting.md").read_text()


def test_jaxwt_baseline_is_the_same_transform_for_haar():
    """jaxwt's zero-padded Haar equals wpjax's periodization Haar at a length divisible by
    2^levels (the bench's claim), coefficient for coefficient (details in pywt's sign)."""
    import jax.numpy as jnp
    import jaxwt
    import numpy as np

    from wpjax import lifting

    x = jnp.asarray(np.random.default_rng(0).normal(size=(3, 64, 2)), jnp.float32)
    theirs = jaxwt.wavedec(x, "haar", mode="zero", level=3, axis=-2)  # [cA3, cD3, cD2, cD1]
    ours = lifting.analyze(x, "haar", levels=3, mode="periodization")
    np.testing.assert_allclose(np.asarray(theirs[0]), np.asarray(ours.approx), atol=1e-5)
    sign, shift = lifting.pywt_convention("haar")
    assert shift == 0
    for t, o in zip(theirs[1:], ours.details[::-1]):
        np.testing.assert_allclose(np.asarray(t), sign * np.asarray(o), atol=1e-5)


def test_train_table_reports_ratio_to_baseline():
    result = {"device": "cpu:cpu", "rows": [
        {"group": "BeT kitchen", "name": "MinGPT", "params": 1e6, "batch": 64,
         "ms_per_step": 1.0, "samples_per_s": 64000.0},
        {"group": "BeT kitchen", "name": "WaveletNet", "params": 3e6, "batch": 64,
         "ms_per_step": 4.0, "samples_per_s": 16000.0},
    ]}
    md = bench_train.to_markdown(result)
    assert "| BeT kitchen | WaveletNet | 3.00 | 64 x 1 | 4.00 | 16000 | 0.25x | - |" in md
    assert "baseline" in md
    result["rows"][1].update(conv_impl="matmul", seeds=3, samples_per_s=48000.0, compile_s=61.4)
    md = bench_train.to_markdown(result)
    assert ("| BeT kitchen | WaveletNet [matmul conv] | 3.00 | 64 x 3 | 4.00 | 48000 | 0.75x "
            "| 61 |") in md


def test_bench_train_compile_only_compiles_without_running():
    out = bench_train.run(bench_train.parser().parse_args(
        ["--preset", "quick", "--trunks", "MinGPT", "--compile-only", "--chunk", "1"]))
    (row,) = out["rows"]
    assert row["compile_s"] > 0 and row["ms_per_step"] != row["ms_per_step"]  # NaN: not run


def test_bench_eval_max_contacts_flag():
    from envs import pusht

    assert bench_eval.parser().parse_args([]).max_contacts == pusht.MAX_CONTACTS
    assert bench_eval.parser().parse_args(["--max-contacts", "all"]).max_contacts is None
    assert bench_eval.parser().parse_args(["--max-contacts", "10"]).max_contacts == 10


def test_bench_policy_times_each_attention_form_at_each_batch(tmp_path):
    res = bench_policy.main(["--preset", "quick", "--batch", "1", "3", "--samplers", "ddim-2",
                             "--repeats", "2", "--dtype", "bfloat16", "--out", str(tmp_path)])
    rows = res["rows"]
    assert [(r["attn_impl"], r["batch"]) for r in rows] == [
        ("einsum", 1), ("einsum", 3), ("reduce", 1), ("reduce", 3)]
    for r in rows:
        assert r["sampler"] == "ddim-2" and 0 < r["min_s"] <= r["median_s"]
        assert r["windows_per_s"] == pytest.approx(r["batch"] / r["median_s"])
        assert r["first_s"] > 0
    # each form's speed is relative to the first form's at the same batch
    assert rows[0]["vs_first"] == rows[1]["vs_first"] == 1.0
    assert rows[2]["vs_first"] == pytest.approx(rows[0]["median_s"] / rows[2]["median_s"])
    assert res["sampling"]["dtype"] == "bfloat16" and res["sampling"]["attn_impl"] is None
    assert res["attn_impls"] == ["einsum", "reduce"]
    saved = json.loads((tmp_path / "bench_policy.json").read_text())["result"]
    assert saved["rows"] == rows
    md = (tmp_path / "bench_policy.md").read_text()
    assert "| ddim-2 | reduce | 3 |" in md and "(bfloat16), median of" in md
    assert "vs einsum" in md
    # one form only, given as the usual single flag value
    args = bench_policy.parser().parse_args(["--attn-impl", "reduce"])
    assert args.attn_impl == ["reduce"]
    with pytest.raises(SystemExit):
        bench_policy.parser().parse_args(["--batch", "0"])


def test_bench_policy_screens_xla_option_sets_in_one_process(tmp_path):
    opts = ["default", "xla_backend_optimization_level=1", "xla_no_such_option=true"]
    res = bench_policy.main(["--preset", "quick", "--batch", "2", "--samplers", "ddim-2",
                             "--repeats", "2",
                             "--rounds", "2", "--attn-impl", "einsum", "--xla-options", *opts,
                             "--out", str(tmp_path)])
    rows = res["rows"]
    assert [r["xla_options"] for r in rows] == opts and res["xla_options"] == opts
    ok, other, bad = rows
    assert ok["vs_first"] == 1.0 and ok["max_abs_diff"] == 0.0
    assert 0 < other["min_s"] <= other["median_s"] and other["max_abs_diff"] < 1e-4
    assert other["vs_first"] == pytest.approx(ok["median_s"] / other["median_s"])
    assert "xla_no_such_option" in bad["error"] and "median_s" not in bad
    md = (tmp_path / "bench_policy.md").read_text()
    assert "in each of 2 rounds" in md and "| XLA options |" in md
    assert "| xla_backend_optimization_level=1 |" in md and "failed: " in md
    # the parser's sets: default, typed values, clear errors
    assert bench_policy.parse_xla_options("default") == {}
    assert bench_policy.parse_xla_options("a=true,b=3,c=0.5,d=x") == {
        "a": True, "b": 3, "c": 0.5, "d": "x"}
    assert bench_policy.options_label({"a": True, "b": 3}) == "a=true,b=3"
    with pytest.raises(SystemExit):
        bench_policy.parser().parse_args(["--xla-options", "novalue"])
    with pytest.raises(RuntimeError, match="every XLA option set failed.*xla_no_such"):
        bench_policy.main(["--preset", "quick", "--batch", "2", "--samplers", "ddim-2",
                           "--repeats", "1",
                           "--attn-impl", "einsum", "--xla-options", "xla_no_such_option=1"])


def test_policy_call_timer_rejects_bad_actions():
    import jax
    import jax.numpy as jnp

    class NaNPolicy:  # the Policy attributes time_policy uses
        obs_horizon, action_horizon = 2, 8

        def act(self, params, obs, *, key):
            return jnp.full((self.action_horizon, 2), jnp.nan) + params

    with pytest.raises(RuntimeError, match="non-finite"):
        bench_policy.time_policy(NaNPolicy(), jnp.float32(0), 2, 1, jax.random.PRNGKey(0))


def test_train_table_compares_equal_seed_counts_and_reports_seed_scaling():
    row = lambda name, seeds, ms: {"group": "DP Push-T", "name": name, "params": 1e6,
                                   "batch": 8, "seeds": seeds, "ms_per_step": ms,
                                   "samples_per_s": 8e3 * seeds / ms}
    result = {"device": "cpu:cpu", "rows": [row("DP-T", 1, 1.0), row("DP-T", 3, 2.0),
                                            row("DP-Wavelet", 1, 4.0), row("DP-Wavelet", 3, 6.0)]}
    md = bench_train.to_markdown(result)
    assert "| DP Push-T | DP-Wavelet | 1.00 | 8 x 1 | 4.00 | 2000 | 0.25x | - |" in md
    assert "| DP Push-T | DP-Wavelet | 1.00 | 8 x 3 | 6.00 | 4000 | 0.33x | - |" in md
    assert "| DP Push-T | DP-Wavelet | 3 / 1 | 1.50x |" in md
    assert "| DP Push-T | DP-T | 3 / 1 | 2.00x |" in md
    assert bench_train.parser().parse_args(["--seeds", "1", "3"]).seeds == [1, 3]
    assert "3 / 1" not in bench_train.to_markdown({**result, "rows": result["rows"][1::2]})
    alone = bench_train.to_markdown({**result, "rows": result["rows"][2:]})  # no DP-T row
    assert "| 6.00 | 4000 | - | - |" in alone and "baseline" not in alone.split("\n", 3)[3]


def test_bench_train_interleaved_rounds_give_the_rows_of_back_to_back_timing():
    out = bench_train.run(bench_train.parser().parse_args(
        ["--preset", "quick", "--trunks", "MinGPT", "--interleave", "--chunk", "1",
         "--repeats", "2"]))
    (row,) = out["rows"]
    assert set(row) == {"params", "batch", "seeds", "compile_s", "ms_per_step", "samples_per_s",
                        "final_loss", "group", "name", "conv_impl"}
    assert row["compile_s"] > 0 and 0 < row["ms_per_step"] < 1e3 * row["compile_s"]
    assert row["samples_per_s"] == pytest.approx(row["batch"] / (row["ms_per_step"] / 1e3))
    assert np.isfinite(row["final_loss"]) and row["params"] > 0
