"""wpjax.lifting_kernels (one-pass Pallas Haar and db2, interpreted on the CPU) against XLA."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import lifting, lifting_kernels

DB2 = lifting._kernel_spec(lifting.WAVELETS["db2"])

RNG = np.random.default_rng(7)


def signal(*shape, dtype=np.float32):
    return jnp.asarray(RNG.normal(size=shape).astype(dtype))


# (shape, levels): leading dims, one and several channel tiles (C = 128 is two tiles of 64),
# an odd number of blocks (48 / 16 = 3, so one block per program), one level up to five, and
# db2 runs whose length is not a power of two (48 and 40 samples)
CASES = [((2, 64, 8), 3), ((3, 2, 48, 4), 4), ((1, 32, 128), 2), ((64, 1), 1), ((2, 64, 2), 5),
         ((2, 40, 4), 3)]


# (wavelet, mode): Haar's block kernels run both modes (they coincide where T divides by
# 2**levels); db2's halo kernels run periodization
PATHS = [("haar", "periodization"), ("haar", "causal"), ("db2", "periodization")]


def assert_coeffs_close(ours, ref, tol=1e-6):
    assert jax.tree.structure(ours) == jax.tree.structure(ref)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32),
                                   rtol=tol, atol=tol)


@pytest.mark.parametrize("wavelet,mode", PATHS)
@pytest.mark.parametrize("shape,levels", CASES)
def test_pallas_analysis_equals_xla(shape, levels, wavelet, mode):
    """Same operations in the same order: equal up to where each compiler contracts a
    multiply-add (a few ulps; bit for bit in most cases)."""
    x = signal(*shape)
    ours = lifting.analyze(x, wavelet, levels=levels, mode=mode, kernel="pallas")
    assert_coeffs_close(ours, lifting.analyze(x, wavelet, levels=levels, mode=mode, kernel="xla"))


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
@pytest.mark.parametrize("shape,levels", CASES)
def test_pallas_synthesis_inverts_either_path(shape, levels, wavelet):
    x = signal(*shape)
    for source in ("pallas", "xla"):
        c = lifting.analyze(x, wavelet, levels=levels, kernel=source)
        back = lifting.synthesize(c, wavelet, kernel="pallas")
        np.testing.assert_allclose(np.asarray(back), np.asarray(x), atol=2e-6)
        ref = lifting.synthesize(c, wavelet, kernel="xla")
        np.testing.assert_allclose(np.asarray(back), np.asarray(ref), atol=1e-6)


@pytest.mark.parametrize("run,lanes", [(16, 8), (32, 4), (8, 16)])
def test_halo_kernels_with_several_runs_per_signal(run, lanes):
    """Runs shorter than the signal: halos cross runs and wrap around the period; runs per
    program span batch rows (tiles from `halo_tiles`)."""
    x = signal(3, 128, 4)
    q, m, cb = lifting_kernels.halo_tiles(3, 128, 4, 3, run, lanes)
    assert (q, m * cb) == (run, lanes) and 128 % q == 0 and (3 * 128 // q) % m == 0
    # runs need not be powers of two: the longest multiple of 2**levels up to `run` dividing T
    assert lifting_kernels.halo_tiles(1, 48, 4, 2, 64, 4)[0] == 48
    assert lifting_kernels.halo_tiles(1, 1000, 4, 3, 64, 4)[0] == 40
    assert lifting_kernels.halo_tiles(1, 16, 4, 4, 64, 4)[0] == 16
    ours = lifting_kernels._halo_analyze(x, DB2, 3, True, run=run, lanes=lanes)
    ref = lifting.analyze(x, "db2", levels=3, kernel="xla")
    assert_coeffs_close(lifting.Coeffs(*ours, "db2", "periodization", 128), ref)
    back = lifting_kernels._halo_synthesize(ref.approx, ref.details, DB2, True, run=run,
                                            lanes=lanes)
    np.testing.assert_allclose(np.asarray(back), np.asarray(x), atol=2e-6)


def test_halo_schedule_covers_every_output_once():
    for q, levels in [(256, 4), (16, 2)]:
        order = lifting_kernels._analysis_order(DB2, levels, q)
        expected = {(lvl, n) for lvl in range(levels) for n in range(q >> (lvl + 1))}
        expected |= {(levels, n) for n in range(q >> levels)}
        assert len(order) == len(expected) and set(order) == expected
        assert sorted(lifting_kernels._synthesis_order(DB2, levels, q)) == list(range(q))


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
def test_pallas_gradients_match_finite_differences_and_xla(wavelet):
    x = signal(2, 32, 4)
    w = signal(2, 8, 4)

    def loss(x, kernel):
        c = lifting.analyze(x, wavelet, levels=2, kernel=kernel)
        y = lifting.synthesize(c.replace(approx=jnp.sin(c.approx)), wavelet, kernel=kernel)
        return jnp.sum(jnp.tanh(c.details[1]) * w) + jnp.sum(y**2)

    g = jax.grad(loss)(x, "pallas")
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(loss)(x, "xla")), atol=1e-5)
    vg = jax.vmap(jax.grad(loss), (0, None))
    np.testing.assert_allclose(np.asarray(vg(x[:, None], "pallas")),
                               np.asarray(vg(x[:, None], "xla")), atol=1e-5)
    eps = 1e-2
    for idx in [(0, 0, 0), (1, 17, 3), (0, 31, 2)]:
        e = jnp.zeros_like(x).at[idx].set(eps)
        fd = (loss(x + e, "pallas") - loss(x - e, "pallas")) / (2 * eps)
        np.testing.assert_allclose(g[idx], fd, rtol=2e-3, atol=2e-3)


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
def test_pallas_under_jit_and_vmap_and_in_bf16(wavelet):
    x = signal(3, 2, 32, 4)
    f = jax.jit(jax.vmap(lambda y: lifting.analyze(y, wavelet, levels=2, kernel="pallas").approx))
    ref = lifting.analyze(x, wavelet, levels=2, kernel="xla").approx
    np.testing.assert_allclose(np.asarray(f(x)), np.asarray(ref), rtol=1e-6, atol=1e-6)
    # 16-bit inputs are lifted in float32 and rounded once: the float32 path, rounded
    xb = x.astype(jnp.bfloat16)
    c = lifting.analyze(xb, wavelet, levels=2, kernel="pallas")
    assert all(leaf.dtype == jnp.bfloat16 for leaf in jax.tree.leaves(c))
    c32 = lifting.analyze(xb.astype(jnp.float32), wavelet, levels=2, kernel="xla")
    assert_coeffs_close(c, jax.tree.map(lambda a: a.astype(jnp.bfloat16), c32), tol=2**-8)
    back = lifting.synthesize(c, wavelet, kernel="pallas")
    assert back.dtype == jnp.bfloat16
    c32 = jax.tree.map(lambda a: a.astype(jnp.float32), c)
    back32 = lifting.synthesize(c32, wavelet, kernel="xla").astype(jnp.bfloat16)
    np.testing.assert_allclose(np.asarray(back, np.float32), np.asarray(back32, np.float32),
                               rtol=2**-8, atol=2**-8)
    np.testing.assert_allclose(np.asarray(back, np.float32), np.asarray(xb, np.float32),
                               atol=0.1)


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
def test_forward_mode_and_compositions_match_xla(wavelet):
    """The kernels are linear primitives: jvp, jacfwd, vmap over any axis, and
    forward-over-reverse (a Hessian-vector product) all compose, and equal XLA's."""
    x, t = signal(2, 32, 4), signal(2, 32, 4)

    def loss(x, kernel):
        c = lifting.analyze(x, wavelet, levels=2, kernel=kernel)
        y = lifting.synthesize(c.replace(approx=jnp.sin(c.approx)), wavelet, kernel=kernel)
        return jnp.sum(jnp.tanh(c.details[1])) + jnp.sum(y**3)

    def close(a, b, tol=1e-4):
        for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=tol, atol=tol)

    analysis = lambda kernel: lambda y: lifting.analyze(y, wavelet, levels=2, kernel=kernel)  # noqa: E731
    close(jax.jvp(analysis("pallas"), (x,), (t,)), jax.jvp(analysis("xla"), (x,), (t,)))
    close(jax.jvp(lambda y: loss(y, "pallas"), (x,), (t,)),
          jax.jvp(lambda y: loss(y, "xla"), (x,), (t,)))
    close(jax.jacfwd(lambda y: loss(y, "pallas"))(x), jax.grad(lambda y: loss(y, "xla"))(x))
    hvp = lambda kernel: jax.jvp(jax.grad(lambda y: loss(y, kernel)), (x,), (t,))[1]  # noqa: E731
    close(hvp("pallas"), hvp("xla"))
    # vmap over the channel axis (the batch moves to the front) and over a tangent only
    vx = jax.vmap(analysis("pallas"), in_axes=2, out_axes=2)(x[..., None])
    close(vx, jax.tree.map(lambda a: a[..., None], analysis("xla")(x)))
    vj = jax.vmap(lambda tt: jax.jvp(analysis("pallas"), (x,), (tt,))[1])(jnp.stack([t, x]))
    close(vj, jax.vmap(lambda tt: jax.jvp(analysis("xla"), (x,), (tt,))[1])(jnp.stack([t, x])))
    # synthesis batched over the details but not the approx (broadcast inside the rule)
    c = lifting.analyze(x, wavelet, levels=2, kernel="xla")
    synth = lambda kernel: lambda d: lifting.synthesize(  # noqa: E731
        c.replace(details=d), wavelet, kernel=kernel)
    ds = jax.tree.map(lambda a: jnp.stack([a, 2 * a]), c.details)
    close(jax.vmap(synth("pallas"))(ds), jax.vmap(synth("xla"))(ds))


def _has_pallas_call(fn, *args) -> bool:
    """Whether `fn` runs the kernels: their primitive (which lowers to the pallas_call)."""
    return lifting_kernels.analyze_p.name in str(jax.make_jaxpr(fn)(*args))


def test_auto_uses_the_kernels_only_on_a_gpu_and_only_where_they_apply():
    x = signal(2, 32, 4)
    run = lambda kernel, wavelet="haar": (  # noqa: E731
        lambda y: lifting.analyze(y, wavelet, levels=2, kernel=kernel)
    )
    assert _has_pallas_call(run("pallas"), x)
    assert not _has_pallas_call(run("xla"), x)
    assert _has_pallas_call(run("auto"), x) == (jax.default_backend() == "gpu")
    assert not _has_pallas_call(run("auto", "db2"), x)  # small: db2's compile not worth it
    big = jax.ShapeDtypeStruct((64, 1024, 64), jnp.float32)  # 2**22 elements
    assert _has_pallas_call(run("auto", "db2"), big) == (jax.default_backend() == "gpu")
    assert _has_pallas_call(run("pallas", "db2"), x)
    causal_db2 = lambda y: lifting.analyze(y, "db2", levels=2, mode="causal")  # noqa: E731
    assert not _has_pallas_call(causal_db2, x)  # the halo kernels run periodization only
    assert not _has_pallas_call(run("auto", "cdf97"), x)  # not orthogonal
    assert not _has_pallas_call(run("auto"), signal(2, 32, 3))  # 3 channels: not a power of 2


@pytest.mark.parametrize(
    "wavelet,shape,levels,kwargs,match",
    [
        ("db2", (2, 32, 4), 2, {"mode": "causal"}, "periodization only"),
        ("cdf53", (2, 32, 4), 2, {}, "not orthogonal"),
        ("haar", (2, 32, 3), 2, {}, "power of two"),
        ("haar", (2, 34, 4), 2, {"mode": "causal"}, "not divisible"),
        ("haar", (2, 1024, 4), 9, {}, "block limit"),
        ("db2", (2, 1024, 4), 6, {}, "at most 5"),
    ],
)
def test_pallas_refuses_what_it_cannot_run(wavelet, shape, levels, kwargs, match):
    with pytest.raises(ValueError, match=match):
        lifting.analyze(signal(*shape), wavelet, levels=levels, kernel="pallas", **kwargs)


def test_unknown_kernel_and_float64_are_refused():
    with pytest.raises(ValueError, match="unknown kernel"):
        lifting.analyze(signal(2, 32, 4), "haar", levels=2, kernel="cuda")
    with jax.enable_x64(True):
        x = jnp.asarray(RNG.normal(size=(2, 32, 4)))
        with pytest.raises(ValueError, match="dtype float64"):
            lifting.analyze(x, "haar", levels=2, kernel="pallas")
        # auto falls back to XLA for float64
        assert lifting.analyze(x, "haar", levels=2).approx.dtype == jnp.float64


def test_tiles_are_powers_of_two_that_divide_the_array():
    for t, c, levels in [(4096, 64, 4), (48, 4, 4), (64, 128, 2), (512, 1, 8)]:
        p, m, cb = lifting_kernels._tiles(t, c, levels)
        assert p == 2**levels and (t // p) % m == 0 and c % cb == 0
        assert all(v & (v - 1) == 0 for v in (m, cb))
        assert p * m * cb <= lifting_kernels._TILE


@pytest.mark.parametrize("wavelet", ["haar", "db2"])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_kernels_lower_to_triton_for_a_gpu_on_any_machine(wavelet, dtype):
    """The GPU path (Pallas -> Triton IR) is lowered here without a GPU, with the default
    tiles, under grad and vmap: one Triton call for each of the analysis, the synthesis and
    their two VJPs. (Compiling the IR needs a GPU; the GPU run of this file does that.)"""
    spec = lifting._kernel_spec(lifting.WAVELETS[wavelet])

    def round_trip(y):
        approx, details = lifting_kernels.analyze(y, spec, 4, False)
        return lifting_kernels.synthesize(approx, details, spec, False)

    fn = jax.jit(jax.vmap(jax.grad(lambda y: jnp.sum(round_trip(y).astype(jnp.float32) ** 2))))
    exported = jax.export.export(
        fn, platforms=["cuda"],
        disabled_checks=[jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")],
    )(jax.ShapeDtypeStruct((2, 4, 512, 64), dtype))
    assert exported.mlir_module().count("xla.gpu.triton") == 4
