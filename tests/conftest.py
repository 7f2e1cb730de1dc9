"""Strict test defaults: every test runs on CPU, deterministic, with warnings as errors;
XLA compiles at -O0 (fast compiles of small programs)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# the suite runs in two worker processes (pyproject addopts): on a GPU (JAX_PLATFORMS=cuda)
# neither may preallocate most of the device's memory
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# Most of the suite's time is XLA compiling small programs for the CPU. LLVM's optimisation
# level sets how fast the compiled code runs (XLA uses no fast-math at any level), and the
# tests run little compiled work, so they compile at -O0, which makes the whole suite faster
# (BENCHMARKS.md, "CPU: quick presets and the test suite"). A level set in XLA_FLAGS by the
# caller wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = " ".join(
        filter(None, [os.environ.get("XLA_FLAGS"), "--xla_backend_optimization_level=0"]))

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "standard")


def pytest_collection_modifyitems(config, items):
    """Tests marked `slow` run only when `-m` names them (`python -m pytest -m slow`, README)."""
    if "slow" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def user_error(capsys):
    """`user_error(main, argv)`: run a CLI's `main(argv)`, which must stop on a user error with
    exit status 2 and one line `<prog>: error: ...` on stderr, no traceback; returns that
    line."""
    def run(main, argv):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2, (e.value.code, err)
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert err.startswith("python -m experiments.") and ": error: " in err, err
        return err

    return run
