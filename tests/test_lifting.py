"""wpjax.lifting against PyWavelets, perfect reconstruction, causality, transforms, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import pywt

from wpjax import lifting

WAVELETS = sorted(lifting.WAVELETS)
RNG = np.random.default_rng(0)


def signal(*shape, dtype=np.float32):
    return jnp.asarray(RNG.normal(size=shape).astype(dtype))


# ------------------------------------------------------------------ pywt parity


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
@pytest.mark.parametrize("levels", [1, 2, 3, 4])
@pytest.mark.parametrize("length", [16, 48, 128])
@pytest.mark.filterwarnings("ignore:Level value of:UserWarning")  # pywt: deep levels, short signal
def test_periodization_matches_pywt_every_level(wavelet, levels, length):
    with jax.enable_x64(True):
        x = RNG.normal(size=(2, length, 3))
        coeffs = lifting.analyze(jnp.asarray(x), wavelet, levels=levels)
        ref = pywt.wavedec(x, wavelet, mode="periodization", level=levels, axis=-2)
        sign, shift = lifting.pywt_convention(wavelet)
        np.testing.assert_allclose(coeffs.approx, ref[0], atol=1e-12)
        for level in range(levels):
            ours = sign * np.roll(np.asarray(coeffs.details[level]), shift, axis=-2)
            np.testing.assert_allclose(ours, ref[-(level + 1)], atol=1e-12)


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
def test_orthogonal_wavelets_preserve_energy(wavelet):
    with jax.enable_x64(True):
        x = jnp.asarray(RNG.normal(size=(4, 64, 2)))
        c = lifting.analyze(x, wavelet, levels=4)
        energy = jnp.sum(c.approx**2) + sum(jnp.sum(d**2) for d in c.details)
        np.testing.assert_allclose(energy, jnp.sum(x**2), rtol=1e-12)


def test_haar_known_values():
    x = jnp.array([[1.0], [3.0], [5.0], [11.0]])
    c = lifting.analyze(x, "haar", levels=1)
    np.testing.assert_allclose(c.approx[:, 0], [4 / np.sqrt(2), 16 / np.sqrt(2)], rtol=1e-6)
    np.testing.assert_allclose(c.details[0][:, 0], [2 / np.sqrt(2), 6 / np.sqrt(2)], rtol=1e-6)


# ------------------------------------------------------------------ perfect reconstruction


def _lengths(mode, levels):
    return [2**levels * 3, 2**levels * 8] if mode == "periodization" else [2**levels, 37, 64]


@pytest.mark.parametrize("wavelet", WAVELETS)
@pytest.mark.parametrize("mode", lifting.MODES)
@pytest.mark.parametrize("levels", [1, 3])
def test_perfect_reconstruction_float32(wavelet, mode, levels):
    for n in _lengths(mode, levels):
        x = signal(3, n, 2)
        c = lifting.analyze(x, wavelet, levels=levels, mode=mode)
        y = lifting.synthesize(c, wavelet, mode=mode, length=n)
        assert y.dtype == jnp.float32 and y.shape == x.shape
        assert float(jnp.max(jnp.abs(y - x))) <= 1e-5


@pytest.mark.parametrize("wavelet", WAVELETS)
@pytest.mark.parametrize("mode", lifting.MODES)
def test_perfect_reconstruction_float64(wavelet, mode):
    with jax.enable_x64(True):
        for levels in (1, 2, 4):
            for n in _lengths(mode, levels):
                x = jnp.asarray(RNG.normal(size=(2, n, 3)))
                c = lifting.analyze(x, wavelet, levels=levels, mode=mode)
                y = lifting.synthesize(c, wavelet, mode=mode, length=n)
                assert y.dtype == jnp.float64
                assert float(jnp.max(jnp.abs(y - x))) <= 1e-12


def test_every_causal_length_reconstructs():
    with jax.disable_jit():  # 128 shapes: eager dispatch is cheaper than 256 compilations
        _reconstruct_lengths(range(8, 24))  # every residue mod 2**3, twice


def _reconstruct_lengths(lengths):
    for n in lengths:
        x = signal(n, 1)
        for wavelet in WAVELETS:
            c = lifting.analyze(x, wavelet, levels=3, mode="causal")
            y = lifting.synthesize(c, wavelet, mode="causal", length=n)
            assert float(jnp.max(jnp.abs(y - x))) <= 1e-5, (wavelet, n)


# ------------------------------------------------------------------ causality


@pytest.mark.parametrize("wavelet", WAVELETS)
@pytest.mark.parametrize("levels", [1, 2, 3])
def test_causal_mode_has_no_future_dependence(wavelet, levels):
    n = 24
    x = signal(n, 1)

    def flat(x):
        c = lifting.analyze(x, wavelet, levels=levels, mode="causal")
        return c

    jac = jax.jacfwd(flat)(x)
    streams = [(levels, jac.approx)] + [(lv + 1, d) for lv, d in enumerate(jac.details)]
    for level, j in streams:
        j = np.asarray(j)[:, 0, :, 0]  # (coeff, time)
        for m in range(j.shape[0]):
            assert np.all(j[m, 2**level * (m + 1) :] == 0.0), (wavelet, level, m)
    # and the transform really depends on the past (not trivially zero)
    assert np.abs(np.asarray(jac.approx)).sum() > 0


@pytest.mark.parametrize("dilations", ["constant", "exponential", (1, 3, 2)])
@pytest.mark.parametrize("depth", [1, 2])
def test_learnable_redundant_is_causal(dilations, depth):
    params = lifting.init(jax.random.key(0), 2, 3, 3, dilations=dilations, depth=depth)
    x = signal(20, 2)
    jac = jax.jacfwd(lambda x: lifting.analyze(x, params))(x)
    for j in (jac.smooth, *jac.details):
        j = np.asarray(j)  # (t_out, c_out, t_in, c_in)
        for t in range(x.shape[0]):
            assert np.all(j[t, :, t + 1 :, :] == 0.0)
        assert np.abs(j).sum() > 0


def test_non_causal_redundant_depends_on_future():
    params = lifting.init(jax.random.key(0), 2, 2, 3, causal=False)
    x = signal(16, 2)
    jac = np.asarray(jax.jacfwd(lambda x: lifting.analyze(x, params).smooth)(x))
    assert any(np.abs(jac[t, :, t + 1 :, :]).sum() > 0 for t in range(15))


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
def test_fixed_redundant_is_causal_and_exact(wavelet):
    params = lifting.fixed(wavelet, 3, dilations="exponential")
    x = signal(2, 30, 3)
    c = lifting.analyze(x, params)
    assert all(s.shape == x.shape for s in (c.smooth, *c.details))
    y = lifting.synthesize(c, params)
    assert float(jnp.max(jnp.abs(y - x))) <= 1e-5
    jac = np.asarray(jax.jacfwd(lambda x: lifting.analyze(x, params).smooth)(x[0, :, :1]))
    for t in range(30):
        assert np.all(jac[t, :, t + 1 :, :] == 0.0)


def test_fixed_haar_redundant_values():
    x = signal(12, 1)
    d = 2
    c = lifting.analyze(x, lifting.fixed("haar", 1, dilations=(d,)))
    np.testing.assert_allclose(c.smooth[d:], (x[d:] + x[:-d]) / 2, rtol=1e-6)
    np.testing.assert_allclose(c.details[0][d:], x[d:] - x[:-d], rtol=1e-6)


def test_fixed_level_roundtrip_with_distinct_streams():
    lvl = lifting.fixed_level("db2")
    even, odd = signal(3, 17, 4), signal(3, 17, 4)
    s, d = lifting.fixed_level_analyze(lvl, even, odd, dilation=2)
    e2, o2 = lifting.fixed_level_synthesize(lvl, s, d, dilation=2)
    assert float(jnp.max(jnp.abs(e2 - even))) <= 1e-5
    assert float(jnp.max(jnp.abs(o2 - odd))) <= 1e-5


def test_learnable_redundant_reconstruction_float32_and_float64():
    params = lifting.init(jax.random.key(1), 4, 4, 3, depth=3)
    x = signal(5, 33, 4)
    y = lifting.synthesize(lifting.analyze(x, params), params)
    assert y.dtype == jnp.float32 and float(jnp.max(jnp.abs(y - x))) <= 1e-5
    with jax.enable_x64(True):
        p64 = lifting.init(jax.random.key(1), 4, 4, 3, depth=3, dtype=jnp.float64)
        x64 = jnp.asarray(RNG.normal(size=(5, 33, 4)))
        y64 = lifting.synthesize(lifting.analyze(x64, p64), p64)
        assert float(jnp.max(jnp.abs(y64 - x64))) <= 1e-12


def test_causal_conv1d_against_numpy():
    x = np.asarray(signal(10, 2))
    k = np.asarray(signal(3, 2, 1))
    y = np.asarray(lifting.causal_conv1d(jnp.asarray(x), jnp.asarray(k), dilation=2))
    ref = np.zeros((10, 1), np.float32)
    for t in range(10):
        for j in range(3):  # tap K-1-j multiplies x[t - j*d]
            if t - 2 * j >= 0:
                ref[t] += x[t - 2 * j] @ k[2 - j]
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("causal", [True, False])
@pytest.mark.parametrize("k, dilation, t", [(3, 1, 10), (3, 2, 10), (2, 8, 5), (4, 3, 16)])
def test_causal_conv1d_matmul_equals_conv(causal, k, dilation, t):
    """The matmul form is the same function as the convolution (spans longer than T too),
    with the same gradients, and stays equal under vmap over kernels (seeds)."""
    x = jnp.asarray(RNG.normal(size=(3, 2, t, 4)), jnp.float32)
    w = jnp.asarray(RNG.normal(size=(3, k, 4, 5)), jnp.float32)

    def f(impl):
        return lambda w_, x_: lifting.causal_conv1d(x_, w_, dilation=dilation, causal=causal,
                                                    impl=impl)

    a, b = f("conv")(w[0], x[0]), f("matmul")(w[0], x[0])
    assert a.shape == b.shape == (2, t, 5)
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    va, vb = jax.vmap(f("conv"))(w, x), jax.vmap(f("matmul"))(w, x)
    np.testing.assert_allclose(vb, va, rtol=1e-5, atol=1e-5)
    ga = jax.grad(lambda w_, x_: (f("conv")(w_, x_) ** 2).sum(), argnums=(0, 1))(w[1], x[1])
    gb = jax.grad(lambda w_, x_: (f("matmul")(w_, x_) ** 2).sum(), argnums=(0, 1))(w[1], x[1])
    for u, v in zip(ga, gb):
        np.testing.assert_allclose(v, u, rtol=1e-4, atol=1e-4)


def test_causal_conv1d_rejects_unknown_impl():
    with pytest.raises(ValueError, match="impl"):
        lifting.causal_conv1d(jnp.ones((4, 2)), jnp.ones((3, 2, 2)), impl="fft")


# ------------------------------------------------------------------ transforms compose


def test_jit_equals_eager_and_vmap_equals_loop():
    x = signal(4, 32, 2)
    eager = lifting.analyze(x, "db2", levels=3)
    jitted = jax.jit(lambda x: lifting.analyze(x, "db2", levels=3))(x)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), eager, jitted)
    vm = jax.vmap(lambda x: lifting.analyze(x, "db2", levels=3, mode="causal"))(x)
    for i in range(4):
        one = lifting.analyze(x[i], "db2", levels=3, mode="causal")
        jax.tree.map(lambda a, b, i=i: np.testing.assert_allclose(a[i], b, atol=1e-6), vm, one)
    params = lifting.init(jax.random.key(0), 2, 2)
    vm = jax.vmap(lambda x: lifting.analyze(x, params))(x)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), vm, lifting.analyze(x, params)
    )


def test_gradients_match_finite_differences():
    with jax.enable_x64(True):
        params = lifting.init(jax.random.key(3), 2, 2, 3, dtype=jnp.float64)
        x = jnp.asarray(RNG.normal(size=(12, 2)))

        def loss(p, x):
            c = lifting.analyze(x, p)
            classical = lifting.analyze(x, "cdf97", levels=2, mode="causal")
            return (
                jnp.sum(jnp.tanh(c.smooth) ** 2)
                + sum(jnp.sum(d**2) for d in c.details)
                + jnp.sum(classical.approx**3)
            )

        gp, gx = jax.grad(loss, argnums=(0, 1))(params, x)
        assert all(np.isfinite(g).all() for g in jax.tree.leaves(gp))
        eps = 1e-6
        for idx in [(0, 0), (5, 1), (11, 0)]:
            e = jnp.zeros_like(x).at[idx].set(eps)
            fd = (loss(params, x + e) - loss(params, x - e)) / (2 * eps)
            np.testing.assert_allclose(gx[idx], fd, rtol=1e-6, atol=1e-8)
        k = params.predict[0][0]
        e = jnp.zeros_like(k).at[1, 0, 1].set(eps)
        bump = lambda s: lifting.RedundantParams(  # noqa: E731
            ((k + s * e,),) + params.predict[1:], params.update, params.dilations
        )
        fd = (loss(bump(1.0), x) - loss(bump(-1.0), x)) / (2 * eps)
        np.testing.assert_allclose(gp.predict[0][0][1, 0, 1], fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_dtype_is_kept(dtype):
    x = signal(16, 2).astype(dtype)
    c = lifting.analyze(x, "cdf53", levels=2, mode="causal")
    assert c.approx.dtype == dtype and all(d.dtype == dtype for d in c.details)
    params = lifting.init(jax.random.key(0), 2, 2)
    assert lifting.analyze(x, params).smooth.dtype == dtype


# ------------------------------------------------------------------ bad input


def test_bad_inputs_have_clear_errors():
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., time, channels\)"):
        lifting.analyze(jnp.ones(16), "haar")
    with pytest.raises(ValueError, match="too short for 4 levels"):
        lifting.analyze(jnp.ones((8, 1)), "haar", levels=4, mode="causal")
    with pytest.raises(ValueError, match="divisible by 8"):
        lifting.analyze(jnp.ones((20, 1)), "db2", levels=3)
    with pytest.raises(ValueError, match="non-finite"):
        lifting.analyze(jnp.ones((16, 1)).at[3, 0].set(jnp.nan), "db2")
    with pytest.raises(ValueError, match="non-finite"):
        lifting.analyze(jnp.ones((16, 1)).at[3, 0].set(jnp.inf), lifting.fixed("haar", 1))
    with pytest.raises(ValueError, match="unknown wavelet 'db7'"):
        lifting.analyze(jnp.ones((16, 1)), "db7")
    with pytest.raises(ValueError, match="unknown mode"):
        lifting.analyze(jnp.ones((16, 1)), "haar", mode="symmetric")
    with pytest.raises(TypeError, match="floating-point"):
        lifting.analyze(jnp.ones((16, 1), jnp.int32), "haar")
    with pytest.raises(ValueError, match="channels=3"):
        lifting.analyze(jnp.ones((16, 2)), lifting.init(jax.random.key(0), 3, 1))
    with pytest.raises(ValueError, match="length=40 conflicts with coeffs.length=16"):
        c = lifting.analyze(jnp.ones((16, 1)), "db2", levels=2, mode="causal")
        lifting.synthesize(c, "db2", mode="causal", length=40)
    with pytest.raises(ValueError, match="unknown fixed redundant wavelet"):
        lifting.fixed("cdf97", 2)
    with pytest.raises(ValueError, match="dilations must be 2 positive ints"):
        lifting.init(jax.random.key(0), 2, 2, dilations=(1,))
