"""wpjax.lifting as a user calls it: coefficients that record their transform, arguments and
coefficient arrays that are checked, `mra` against PyWavelets, and the band plot."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import pywt

from wpjax import lifting, viz

RNG = np.random.default_rng(11)
WAVELETS = sorted(lifting.WAVELETS)


def signal(*shape):
    return jnp.asarray(RNG.normal(size=shape).astype(np.float32))


def max_err(a, b) -> float:
    return float(jnp.max(jnp.abs(a - b)))


# ------------------------------------------------------------------ the record


@pytest.mark.parametrize("wavelet,mode", [("haar", "periodization"), ("db2", "causal"),
                                           ("cdf53", "periodization"), ("cdf97", "causal")])
def test_synthesize_needs_nothing_but_the_coefficients(wavelet, mode):
    """`synthesize(analyze(x, "haar", levels=3))` inverts Haar, not a default wavelet (db2,
    with errors the size of the signal): the coefficients carry wavelet, mode and length."""
    n = 24 if mode == "periodization" else 37  # shapes of test_lifting's reconstruction tests
    x = signal(3, n, 2)
    c = lifting.analyze(x, wavelet, levels=3, mode=mode)
    assert (c.wavelet, c.mode, c.length, c.levels) == (wavelet, mode, n, 3)
    assert max_err(lifting.synthesize(c), x) <= 1e-5


def test_an_explicit_argument_must_agree_with_the_record():
    x = signal(2, 16, 3)
    c = lifting.analyze(x, "haar", levels=3)
    with pytest.raises(ValueError, match="wavelet='db2' conflicts with coeffs.wavelet='haar'"):
        lifting.synthesize(c, "db2")
    with pytest.raises(ValueError, match="mode='causal' conflicts with coeffs.mode='periodiz"):
        lifting.synthesize(c, mode="causal")
    with pytest.raises(ValueError, match="length=32 conflicts with coeffs.length=16"):
        lifting.synthesize(c, length=32)
    # agreeing arguments (the old calling convention) still work, numpy ints included
    d = lifting.analyze(x, "db2", levels=2)
    y = lifting.synthesize(d, "db2", mode="periodization", length=np.int64(16))
    assert max_err(y, x) <= 1e-5
    with pytest.raises(ValueError, match="unknown wavelet 'db7'"):
        lifting.synthesize(d, "db7")
    with pytest.raises(TypeError, match="redundant params cannot synthesize"):
        lifting.synthesize(d, lifting.fixed("haar", 2))


def test_the_record_passes_through_jit_vmap_grad_and_tree_map():
    x = signal(4, 32, 2)
    jitted = jax.jit(lambda x: lifting.analyze(x, "haar", levels=2, mode="causal"))(x)
    assert (jitted.wavelet, jitted.mode, jitted.length) == ("haar", "causal", 32)
    batched = jax.vmap(lambda x: lifting.analyze(x, "cdf53", levels=2, mode="causal"))(x)
    assert batched.wavelet == "cdf53" and batched.approx.shape[0] == 4
    assert max_err(jax.vmap(lifting.synthesize)(batched), x) <= 1e-5
    # synthesize under jit takes Coeffs as an argument (the record is static)
    assert max_err(jax.jit(lifting.synthesize)(batched), x) <= 1e-5
    doubled = jax.tree.map(lambda a: 2 * a, lifting.analyze(x, "db2", levels=2))
    assert doubled.wavelet == "db2" and max_err(lifting.synthesize(doubled), 2 * x) <= 1e-5
    c = lifting.analyze(x, "db2", levels=2)
    g = jax.grad(lambda c: jnp.sum(lifting.synthesize(c) ** 2))(c)
    assert isinstance(g, lifting.Coeffs) and (g.wavelet, g.mode, g.length) == ("db2",
                                                                              "periodization", 32)
    # orthogonal: d|x|^2/dc = 2c
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, 2 * b, atol=1e-4), g, c)
    # the record is part of the tree structure: another wavelet's coefficients do not mix
    assert jax.tree.structure(c) != jax.tree.structure(lifting.analyze(x, "haar", levels=2))
    r = lifting.analyze(x, lifting.init(jax.random.key(0), 2, 2))
    assert jax.jit(lambda r: r)(r).dilations == (2, 2)


# ------------------------------------------------------------------ arguments


def test_levels_takes_numpy_integers_and_refuses_bools():
    x = signal(16, 2)
    assert lifting.analyze(x, "haar", levels=np.int64(2)).levels == 2
    assert lifting.mra(x, "haar", levels=np.int32(2)).shape == (3, 16, 2)
    assert len(lifting.init(jax.random.key(0), np.int64(2), np.int64(3)).dilations) == 3
    assert lifting.fixed("haar", np.int64(2), dilations=(np.int64(1), 2)).dilations == (1, 2)
    assert lifting.valid_lengths(np.int64(2), limit=8) == [4, 8]
    for bad in (True, 2.0, "2"):
        with pytest.raises(TypeError, match="levels must be an int >= 1"):
            lifting.analyze(x, "haar", levels=bad)
    with pytest.raises(TypeError, match="levels must be an int"):
        lifting.init(jax.random.key(0), 2, levels=True)
    with pytest.raises(TypeError, match="channels must be an int"):
        lifting.init(jax.random.key(0), 2.5, 2)
    with pytest.raises(ValueError, match="levels must be an int >= 1, got 0"):
        lifting.fixed("haar", 0)
    with pytest.raises(ValueError, match="dilations must be 2 positive ints"):
        lifting.fixed("haar", 2, dilations=(1.5, 2))
    with pytest.raises(ValueError, match="'constant', 'exponential'"):
        lifting.init(jax.random.key(0), 2, 2, dilations="linear")


def test_redundant_params_fix_levels_and_take_no_mode():
    x = signal(16, 2)
    params = lifting.init(jax.random.key(0), 2, 3)
    assert lifting.analyze(x, params, levels=3).levels == 3  # agreeing is fine
    with pytest.raises(ValueError, match="levels=2 conflicts with the params' 3 levels"):
        lifting.analyze(x, params, levels=2)
    with pytest.raises(ValueError, match="mode='causal' applies to classical wavelets only"):
        lifting.analyze(x, params, mode="causal")
    with pytest.raises(ValueError, match="kernel='pallas' runs classical wavelets only"):
        lifting.analyze(x, params, kernel="pallas")


# ------------------------------------------------------------------ coefficient arrays


def test_empty_details_is_a_clear_error():
    approx = signal(2, 4, 3)
    with pytest.raises(ValueError, match="Coeffs.details is empty"):
        lifting.Coeffs(approx, (), "haar", "periodization", 4)
    with pytest.raises(ValueError, match="RedundantCoeffs.details is empty"):
        lifting.RedundantCoeffs(approx, (), "learned", ())
    with pytest.raises(TypeError, match="details must be a tuple of arrays"):
        lifting.Coeffs(approx, approx, "haar", "periodization", 8)


def test_hand_built_coeffs_are_checked_against_their_record():
    with pytest.raises(ValueError, match="unknown wavelet 'db4'"):
        lifting.Coeffs(signal(4, 1), (signal(4, 1),), "db4", "periodization", 8)
    with pytest.raises(ValueError, match="Coeffs.mode: unknown mode 'zero'"):
        lifting.Coeffs(signal(4, 1), (signal(4, 1),), "haar", "zero", 8)
    with pytest.raises(ValueError, match="not divisible by 2\\*\\*levels = 2"):
        lifting.Coeffs(signal(4, 1), (signal(4, 1),), "haar", "periodization", 9)
    c = lifting.Coeffs(signal(4, 1), [signal(4, 1)], "haar", "periodization", 8)
    assert isinstance(c.details, tuple)  # a list becomes a tuple (one tree structure)
    wrong_time = lifting.Coeffs(signal(4, 1), (signal(4, 1),), "haar", "periodization", 16)
    with pytest.raises(ValueError, match="coeffs.approx has 4 time steps, but a length-16"):
        lifting.synthesize(wrong_time)


@pytest.mark.parametrize("kernel", ["xla", "pallas"])
def test_channel_batch_or_dtype_mismatch_between_coefficient_arrays_is_named(kernel):
    """A detail with one channel must not broadcast against two, nor one with another batch
    end in a broadcasting error from inside the transform."""
    c = lifting.analyze(signal(4, 32, 2), "haar", levels=2)
    fewer_channels = c.replace(details=(c.details[0][..., :1], c.details[1]))
    with pytest.raises(ValueError, match=r"coeffs.details\[0\] \(level 1\) must have shape "
                       r"\(4, 16, 2\).*got \(4, 16, 1\)"):
        lifting.synthesize(fewer_channels, kernel=kernel)
    other_batch = c.replace(details=(c.details[0], c.details[1][:2]))
    with pytest.raises(ValueError, match=r"coeffs.details\[1\] \(level 2\).*batch \(4,\)"):
        lifting.synthesize(other_batch, kernel=kernel)
    other_time = c.replace(details=(c.details[0][:, :8], c.details[1]))
    with pytest.raises(ValueError, match="16 time steps of a length-32 signal"):
        lifting.synthesize(other_time, kernel=kernel)
    mixed = c.replace(details=(c.details[0].astype(jnp.bfloat16), c.details[1]))
    with pytest.raises(TypeError, match=r"coeffs.details\[0\] has dtype bfloat16"):
        lifting.synthesize(mixed, kernel=kernel)


def test_redundant_streams_and_params_are_checked():
    x = signal(4, 16, 2)
    params = lifting.init(jax.random.key(0), 2, 2)
    r = lifting.analyze(x, params)
    with pytest.raises(ValueError, match=r"coeffs.details\[0\] \(level 1\) must have the shape "
                       r"of coeffs.smooth \(4, 16, 2\).*got \(4, 16, 1\)"):
        lifting.synthesize(r.replace(details=(r.details[0][..., :1], r.details[1])), params)
    with pytest.raises(ValueError, match=r"coeffs.details\[1\].*got \(2, 16, 2\)"):
        lifting.synthesize(r.replace(details=(r.details[0], r.details[1][:2])), params)
    three = lifting.init(jax.random.key(0), 3, 2)
    with pytest.raises(ValueError, match="coeffs.smooth must have shape .* channels=3 "
                       r"\(from params\), got \(4, 16, 2\)"):
        lifting.synthesize(r, three)
    # params stacked over seeds, passed without vmap
    stacked = jax.vmap(lambda k: lifting.init(k, 2, 2))(jax.random.split(jax.random.key(0), 3))
    with pytest.raises(ValueError, match=r"params.predict\[0\]\[0\] must have shape "
                       r"\(kernel_size, C, C\).*jax.vmap"):
        lifting.analyze(x, stacked)
    seeds = jax.vmap(lambda p: lifting.analyze(x, p))(stacked)  # the way to run them
    assert max_err(jax.vmap(lifting.synthesize)(seeds, stacked), x[None]) <= 1e-5


def test_redundant_coeffs_record_their_lifting():
    x = signal(16, 2)
    learned = lifting.init(jax.random.key(0), 2, 2)
    r = lifting.analyze(x, learned)
    assert (r.lifting, r.dilations, r.causal) == ("learned", (2, 2), True)
    with pytest.raises(ValueError, match="learned redundant lifting: pass its params"):
        lifting.synthesize(r)
    with pytest.raises(ValueError, match=r"params \(lifting='haar', dilations=\(2, 2\), "
                       r"causal=True\) are not the lifting that made coeffs \(lifting='learned'"):
        lifting.synthesize(r, lifting.fixed("haar", 2))  # would run, and return garbage
    with pytest.raises(ValueError, match=r"dilations=\(1, 2\)"):
        lifting.synthesize(r, lifting.init(jax.random.key(0), 2, 2, dilations="exponential"))
    with pytest.raises(ValueError, match="causal=False"):
        lifting.synthesize(r, lifting.init(jax.random.key(0), 2, 2, causal=False))
    with pytest.raises(ValueError, match="mode and length apply to classical Coeffs"):
        lifting.synthesize(r, learned, length=16)
    with pytest.raises(TypeError, match="synthesized with the params that analyzed them"):
        lifting.synthesize(r, "haar")
    fixed = lifting.analyze(x, lifting.fixed("db2", 2, dilations="exponential"))
    assert (fixed.lifting, fixed.dilations) == ("db2", (1, 2))
    assert max_err(lifting.synthesize(fixed), x) <= 1e-5  # rebuilt from the record


# ------------------------------------------------------------------ mra


@pytest.mark.parametrize("ours,theirs", [("haar", "haar"), ("db2", "db2"),
                                         ("cdf53", "bior2.2"), ("cdf97", "bior4.4")])
@pytest.mark.filterwarnings("ignore:Level value of:UserWarning")  # pywt: short for bior4.4
def test_mra_equals_pywt_dwt_mra_in_periodization(ours, theirs):
    """pywt.mra(transform="dwt", mode="periodization") is the same projection: our
    coefficients differ from pywt's only by a sign, shift or scale within each band."""
    with jax.enable_x64(True):
        x = RNG.normal(size=(2, 32, 3))
        bands = lifting.mra(jnp.asarray(x), ours, levels=3)
        ref = pywt.mra(x, theirs, level=3, axis=-2, transform="dwt", mode="periodization")
        assert bands.shape == (4, 2, 32, 3)
        np.testing.assert_allclose(bands, np.stack(ref[::-1]), atol=1e-10)


def test_mra_bands_sum_to_the_signal_for_every_transform():
    x = signal(2, 21, 2)
    transforms = [("db2", "causal"),
                  (lifting.init(jax.random.key(1), 2, 3, depth=2), None),
                  (lifting.init(jax.random.key(2), 2, 2, causal=False, dilations="exponential"),
                   None),
                  (lifting.fixed("haar", 3, dilations="exponential"), None)]
    for wavelet, mode in transforms:
        levels = 3 if mode else None
        bands = lifting.mra(x, wavelet, levels=levels, mode=mode)
        assert bands.shape[1:] == x.shape and bands.shape[0] == (levels or
                                                                 len(wavelet.dilations)) + 1
        assert max_err(bands.sum(0), x) <= 2e-5, wavelet
        assert min(float(jnp.abs(b).max()) for b in bands) > 1e-3  # no band is trivially zero
    jitted = jax.jit(lambda x: lifting.mra(x, "haar", levels=2, mode="causal"))(x)
    np.testing.assert_allclose(jitted, lifting.mra(x, "haar", levels=2, mode="causal"), atol=1e-6)


def _band_responses(params, t=128):
    """Each band's response (bands, t) to a unit impulse at t=0 (the bands are causal
    filters, so this is their impulse response while t exceeds its span)."""
    x = jnp.zeros((t, 1)).at[0, 0].set(1.0)
    return np.abs(np.fft.rfft(np.asarray(lifting.mra(x, params))[..., 0], axis=-1))


def _centroids(response):
    power = response**2
    return (power * np.arange(power.shape[-1])).sum(-1) / power.sum(-1)


def test_constant_dilation_bands_do_not_split_octaves():
    """docs/lifting.md's claim. With dilation 2 at every level each band is a filter in
    z^-2, so its gain at f equals its gain at 1/2 - f, at any weights: it cannot separate
    the octaves below and above a quarter of the sampling rate. Exponential dilations
    (à trous) do split them for the fixed Haar, finest band highest."""
    for seed in range(3):
        resp = _band_responses(lifting.init(jax.random.key(seed), 1, 3, depth=2))
        np.testing.assert_allclose(resp, resp[:, ::-1], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(_centroids(resp), 32.0, atol=1e-3)  # bin 32 of 64 = T/4
    fixed = _band_responses(lifting.fixed("haar", 3))
    np.testing.assert_allclose(fixed, fixed[:, ::-1], rtol=1e-4, atol=1e-5)
    haar = _band_responses(lifting.fixed("haar", 3, dilations="exponential"))
    assert np.abs(haar - haar[:, ::-1]).max() > 0.1
    centroids = _centroids(haar)  # finest detail first, smooth last
    assert np.all(np.diff(centroids) < -3.0), centroids


# ------------------------------------------------------------------ plot


def test_plot_bands_draws_the_sequence_and_each_band(tmp_path):
    x = jnp.cumsum(signal(64, 3), axis=0)
    bands = lifting.mra(x, "haar", levels=3)
    fig = viz.plot_bands(x, bands, channels=(0, 2), channel_names=("x", "z"),
                         path=tmp_path / "bands.png", title="Haar")
    assert (tmp_path / "bands.png").stat().st_size > 1000
    axes = fig.get_axes()
    assert [ax.get_title() for ax in axes] == ["x", "z"]
    lines = axes[1].get_lines()
    assert [ln.get_label() for ln in lines] == ["sequence", "f-1", "f-2", "f-3", "f-4"]
    np.testing.assert_allclose(lines[0].get_ydata(), x[:, 2])
    np.testing.assert_allclose(lines[4].get_ydata(), bands[3, :, 2])
    assert lines[0].get_color() == "#1f77b4"
    rows = viz.plot_bands(x, bands, rows=True, labels=["d1", "d2", "d3", "a3"])
    assert len(rows.get_axes()) == 5 * 3
    with pytest.raises(ValueError, match=r"bands must have shape \(bands, time, channels\)"):
        viz.plot_bands(x, bands[:, :32])
    with pytest.raises(ValueError, match=r"channels must be indices in \[0, 3\)"):
        viz.plot_bands(x, bands, channels=(3,))
    with pytest.raises(ValueError, match="labels must name the 4 bands"):
        viz.plot_bands(x, bands, labels=["a"])


# ------------------------------------------------------------------ docs/lifting.md


DOC = Path(__file__).resolve().parents[1] / "docs" / "lifting.md"
MEASUREMENT = "T, LEVELS = 256, 3"  # first line of the page's centroid script


def _doc_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


def test_the_python_blocks_of_docs_lifting_run_as_written(tmp_path, monkeypatch):
    """Every ```python block of docs/lifting.md, in order, in one namespace (the centroid
    script, which takes longer, is the slow test below)."""
    blocks = [b for b in _doc_blocks() if not b.startswith(MEASUREMENT)]
    assert len(blocks) >= 4
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(DOC), "exec"), namespace)  # noqa: S102 - the doc's own code
    assert (tmp_path / "bands.png").stat().st_size > 1000
    assert namespace["c"].lifting == "haar"  # the fixed block ran last


@pytest.mark.slow
def test_docs_lifting_centroid_table_is_what_its_script_prints(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in _doc_blocks():
        exec(compile(block, str(DOC), "exec"), namespace)  # noqa: S102 - the doc's own code
    printed = {}
    for line in capsys.readouterr().out.splitlines():
        name, rest = line.split(" centroids ")
        printed[name.strip()] = [float(v) for v in rest.split("]")[0].strip(" [").split()]
    table = {}
    for row in re.findall(r"^\| ([^|]+?) \| ([\d. /]+) \|", DOC.read_text(), flags=re.M):
        table[row[0].replace(" (3 levels)", "")] = [float(v) for v in row[1].split(" / ")]
    assert len(printed) == 8 and set(printed) <= set(table), (printed, table)
    for name, values in printed.items():
        np.testing.assert_allclose(values, table[name], atol=0.15, err_msg=name)
