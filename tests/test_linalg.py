"""wpjax.linalg: unrolled tiny-matrix Cholesky / triangular solves against numpy and MJX."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import linalg

RNG = np.random.default_rng(3)


def spd(batch: tuple[int, ...], n: int) -> np.ndarray:
    x = RNG.normal(size=(*batch, n, n))
    return (x @ np.swapaxes(x, -1, -2) + n * np.eye(n)).astype(np.float32)


@pytest.mark.parametrize("n", [1, 2, 5, 8])
def test_cholesky_unrolled_matches_numpy_and_reads_the_lower_triangle(n):
    a = spd((3, 2), n)
    ref = np.linalg.cholesky(a.astype(np.float64))
    junk_upper = a + np.triu(RNG.normal(size=(n, n)), 1).astype(np.float32)
    ours = np.asarray(jax.jit(linalg.cholesky_unrolled)(jnp.asarray(junk_upper)))
    np.testing.assert_allclose(ours, ref, rtol=2e-5, atol=2e-5)
    assert not np.triu(ours, 1).any()


def test_cholesky_unrolled_gives_nan_from_a_non_positive_pivot():
    a = np.diag([4.0, -1.0, 9.0]).astype(np.float32)
    ours = np.asarray(linalg.cholesky_unrolled(jnp.asarray(a)))
    assert ours[0, 0] == 2.0 and np.isnan(ours[1, 1])


@pytest.mark.parametrize("left_side,lower,transpose_a,unit_diagonal",
                         list(itertools.product((True, False), repeat=4)))
def test_triangular_solve_unrolled_solves_op_a(left_side, lower, transpose_a, unit_diagonal):
    m, k = 5, 3
    full = np.tril(RNG.normal(size=(2, m, m))) + 3 * np.eye(m)
    a = full if lower else np.swapaxes(full, -1, -2)
    if unit_diagonal:
        a = a - np.diagonal(a, axis1=-2, axis2=-1)[..., None] * np.eye(m) + np.eye(m)
    # the triangle `lower` does not name is junk the solve must not read
    junk = np.triu(RNG.normal(size=(m, m)), 1)
    given = a + (junk if lower else junk.T)
    op = np.swapaxes(a, -1, -2) if transpose_a else a
    b = RNG.normal(size=(2, m, k) if left_side else (2, k, m))
    x = np.asarray(linalg.triangular_solve_unrolled(
        jnp.asarray(given, jnp.float32), jnp.asarray(b, jnp.float32), left_side=left_side,
        lower=lower, transpose_a=transpose_a, unit_diagonal=unit_diagonal))
    np.testing.assert_allclose(op @ x if left_side else x @ op, b, rtol=1e-4, atol=1e-4)


def _cho_solve(a, b):
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b)


def _hlo(fun, *args):
    jax.clear_caches()  # nested jits keep the lowering of their first call otherwise
    return jax.jit(fun).lower(*args).as_text()


def test_installed_lowering_replaces_the_library_calls_of_small_matrices_only():
    small, b = jnp.asarray(spd((4,), 5)), jnp.asarray(RNG.normal(size=(4, 5, 2)), jnp.float32)
    big = jnp.asarray(spd((2,), linalg.MAX_UNROLLED + 1))
    was_installed = linalg.installed("cpu")  # a PushT(unrolled_linalg=True) may have
    linalg.restore_lowerings()
    try:
        assert not linalg.installed("cpu")
        assert "custom_call" in _hlo(_cho_solve, small, b)  # LAPACK's potrf and trsm
        ref = np.asarray(jax.jit(_cho_solve)(small, b))
        g_ref = jax.grad(lambda a: jnp.sum(_cho_solve(a, b) ** 2))(small)
        with linalg.unrolled_lowerings(("cpu",)) as ok:
            assert ok and linalg.installed("cpu")
            hlo_small = _hlo(_cho_solve, small, b)
            hlo_big = _hlo(jnp.linalg.cholesky, big)
            ours = np.asarray(jax.jit(_cho_solve)(small, b))
            # cholesky's jvp goes through triangular solves too
            g = jax.grad(lambda a: jnp.sum(_cho_solve(a, b) ** 2))(small)
        assert not linalg.installed("cpu")
        assert "custom_call" in _hlo(_cho_solve, small, b)  # restored
    finally:
        if was_installed:
            linalg.install_unrolled_lowerings()
        jax.clear_caches()
    assert "custom_call" not in hlo_small and "triangular_solve" not in hlo_small
    assert "custom_call" in hlo_big  # larger than MAX_UNROLLED: LAPACK, as before
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-4, atol=1e-4)


def test_pusht_installs_it_on_request_and_its_step_then_has_no_library_call():
    from envs.pusht import PushT

    was_installed = linalg.installed("cpu")
    try:
        env = PushT(unrolled_linalg=True)
        assert linalg.installed("cpu") and linalg.installed("cuda")
        state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))  # lowering needs shapes only
        step = _hlo(lambda s: env.step(s, jnp.array([200.0, 300.0])).obs, state)
    finally:
        if not was_installed:  # later tests run with LAPACK, as PushT() does on a CPU
            linalg.restore_lowerings()
        jax.clear_caches()
    assert "custom_call" not in step


def test_pusht_lowers_them_on_gpus_by_default_and_the_last_env_decides():
    from envs.pusht import PushT

    was_installed = linalg.installed("cpu")
    try:
        PushT()  # default: the GPU platforms only; a CPU keeps LAPACK (compile time)
        assert all(linalg.installed(p) for p in linalg.GPU_PLATFORMS)
        assert not linalg.installed("cpu")
        assert linalg.in_force() == (jax.default_backend() == "gpu")
        PushT(unrolled_linalg=True)
        assert all(linalg.installed(p) for p in linalg.PLATFORMS) and linalg.in_force()
        PushT(unrolled_linalg=False)  # library calls everywhere, whatever came before
        assert not any(linalg.installed(p) for p in linalg.PLATFORMS)
        assert not linalg.in_force()
        with pytest.raises(TypeError, match="unrolled_linalg must be None, True or False"):
            PushT(unrolled_linalg="gpu")
    finally:
        linalg.restore_lowerings()
        if was_installed:
            linalg.install_unrolled_lowerings()
        jax.clear_caches()


def test_pusht_warns_where_the_lowering_cannot_be_installed(monkeypatch):
    from envs.pusht import PushT

    linalg.restore_lowerings()  # an earlier PushT's rules (PushT restores them first)
    monkeypatch.setattr(linalg, "_table", lambda: None)  # a JAX whose table is unknown
    with pytest.warns(RuntimeWarning, match="keeps its LAPACK"):
        PushT(unrolled_linalg=True)
