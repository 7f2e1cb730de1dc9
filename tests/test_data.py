import json
import os
import sys
import zipfile
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import data


def two_episodes():
    # episode 0: frames 0..3 (len 4), episode 1: frames 4..9 (len 6); obs = frame id
    n = 10
    obs = np.arange(n, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    act = -np.arange(n, dtype=np.float32)[:, None]
    return data.EpisodeDataset.create(obs, act, [4, 10], state=np.zeros((n, 3)), meta={"a": 1})


def test_window_padding_matches_dp():
    ds = two_episodes()
    idx = data.make_window_index(ds.episode_ends, horizon=4, pad_before=1, pad_after=2)
    # ep0 len 4: starts -1..2 (4 windows); ep1 len 6: starts -1..4 (6 windows)
    assert idx.n_windows == 10
    w = data.gather_windows(idx, ds.obs[:, 0], jnp.arange(10))
    w = np.asarray(w).astype(int).tolist()
    assert w[0] == [0, 0, 1, 2]  # padded before with first frame
    assert w[3] == [2, 3, 3, 3]  # padded after with last frame
    assert w[4] == [4, 4, 5, 6]
    assert w[9] == [8, 9, 9, 9]
    # DP reference semantics: start in [-pad_before, L - horizon + pad_after], clip to episode
    for k, (s, e) in enumerate([(0, 4)] * 4 + [(4, 10)] * 6):
        st = (k - 1) if k < 4 else (k - 4 - 1)
        ref = [min(max(s + st + j, s), e - 1) for j in range(4)]
        assert w[k] == ref


def test_window_too_short_raises():
    with pytest.raises(ValueError, match="too short"):
        data.make_window_index(np.array([3]), horizon=5)
    with pytest.raises(ValueError, match="pad_before"):
        data.make_window_index(np.array([3]), horizon=2, pad_before=2)


def test_sample_batch_in_jit():
    ds = two_episodes()
    idx = data.make_window_index(ds.episode_ends, 3)
    f = jax.jit(lambda k: data.sample_batch(idx, ds.obs, ds.action, 16, key=k))
    b = f(jax.random.key(0))
    assert b.obs.shape == (16, 3, 2) and b.action.shape == (16, 3, 1)
    # every window lies inside one episode and is consecutive
    o = np.asarray(b.obs[..., 0])
    assert np.all(np.diff(o, axis=1) == 1)
    assert not np.any((o[:, 0] <= 3) & (o[:, -1] >= 4))
    b2 = f(jax.random.key(0))
    np.testing.assert_array_equal(b.obs, b2.obs)


def test_normalizer_round_trip_and_constant_dims():
    x = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    x[:, 2] = 4.0
    nz = data.fit_normalizer(x)
    y = nz.normalize(jnp.asarray(x))
    np.testing.assert_allclose(y[:, :2].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(y[:, :2].max(0), 1, atol=1e-6)
    np.testing.assert_allclose(y[:, 2], 0, atol=1e-6)
    np.testing.assert_allclose(nz.unnormalize(y), x, atol=1e-5)
    # pytree
    assert len(jax.tree.leaves(nz)) == 2


def test_split_by_episode_deterministic():
    obs = np.zeros((20, 1))
    ds = data.EpisodeDataset.create(obs, obs, np.arange(2, 21, 2))
    tr, va = data.split_episodes(ds, 0.3, seed=1)
    tr2, va2 = data.split_episodes(ds, 0.3, seed=1)
    assert va.n_episodes == 3 and tr.n_episodes == 7
    np.testing.assert_array_equal(tr.episode_ends, tr2.episode_ends)
    np.testing.assert_array_equal(va.obs, va2.obs)
    assert data.split_episodes(ds, 0.0)[1] is None


def test_npz_round_trip(tmp_path):
    ds = two_episodes()
    p = tmp_path / "d.npz"
    data.save_npz(p, ds)
    ds2 = data.load_npz(p)
    np.testing.assert_array_equal(ds.obs, ds2.obs)
    np.testing.assert_array_equal(ds.action, ds2.action)
    np.testing.assert_array_equal(ds.episode_ends, ds2.episode_ends)
    np.testing.assert_array_equal(ds.state, ds2.state)
    assert ds2.meta_dict() == {"a": 1}


@pytest.mark.parametrize(
    "arrays,msg",
    [
        (dict(obs=np.zeros((4, 2)), action=np.zeros((4, 1))), "lacks keys"),
        (dict(obs=np.zeros((4, 2)), action=np.zeros((4, 1)), episode_ends=[3, 2]), "increasing"),
        (dict(obs=np.zeros((4, 2)), action=np.zeros((4, 1)), episode_ends=[2, 5]), "must equal N"),
        (dict(obs=np.zeros((4, 2)), action=np.zeros((3, 1)), episode_ends=[4]), "mismatch"),
        (dict(obs=np.full((4, 2), np.nan), action=np.zeros((4, 1)), episode_ends=[4]), "NaN"),
        (dict(obs=np.zeros((4,)), action=np.zeros((4, 1)), episode_ends=[4]), "obs must have"),
    ],
)
def test_corrupt_npz(tmp_path, arrays, msg):
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    with pytest.raises(ValueError, match=msg):
        data.load_npz(p)


def test_not_a_file(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read"):
        data.load_npz(p)


def _saved(tmp_path):
    p = tmp_path / "demos.npz"
    rng = np.random.default_rng(0)
    ds = data.EpisodeDataset.create(rng.normal(size=(400, 5)), rng.normal(size=(400, 2)),
                                    [150, 400])
    data.save_npz(p, ds)
    return p


def _one_line_error(path, match):
    with pytest.raises(data.DatasetError, match=match) as e:
        data.load_npz(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    err = e.value  # no chained traceback ("During handling of the above exception ...")
    assert err.__cause__ is None and (err.__context__ is None or err.__suppress_context__)
    return msg


def test_truncated_npz_names_the_file_and_the_fix(tmp_path):
    """It used to raise zipfile.BadZipFile without the path."""
    p = _saved(tmp_path)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    msg = _one_line_error(p, "truncated or damaged")
    assert "re-create it" in msg
    # a damaged member behind an intact zip directory: flip bytes inside the compressed obs
    p.write_bytes(raw)
    with zipfile.ZipFile(p) as z:
        info = z.getinfo("obs.npy")
    cut = bytearray(raw)
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 100
    cut[start:start + 16] = bytes(b ^ 0xFF for b in cut[start:start + 16])
    p.write_bytes(bytes(cut))
    _one_line_error(p, "damaged")


def test_random_bytes_are_not_called_pickled_data(tmp_path):
    p = tmp_path / "random.npz"
    p.write_bytes(np.random.default_rng(1).bytes(2000))
    msg = _one_line_error(p, "not a .npz \\(zip\\) file")
    assert "pickle" not in msg
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    _one_line_error(empty, "empty")
    _one_line_error(tmp_path / "absent.npz", "does not exist")


def test_missing_key_and_wrong_shape_name_the_file(tmp_path):
    p = tmp_path / "nokey.npz"
    np.savez(p, obs=np.zeros((4, 2)), action=np.zeros((4, 1)))
    msg = _one_line_error(p, r"lacks keys \['episode_ends'\]")
    assert "save_npz" in msg
    p = tmp_path / "shape.npz"
    np.savez(p, obs=np.zeros((4, 2)), action=np.zeros((4, 1, 1)), episode_ends=[4])
    _one_line_error(p, r"action must have shape \(N, action_dim\), got \(4, 1, 1\)")
    p = tmp_path / "single.npy"
    np.save(p, np.zeros(3))
    _one_line_error(p, "single array")
    assert issubclass(data.DatasetError, ValueError)


def _write_zarr(root, name, arr, chunks, compressor):
    d = os.path.join(root, name)
    os.makedirs(d)
    meta = {
        "zarr_format": 2,
        "shape": list(arr.shape),
        "chunks": list(chunks),
        "dtype": arr.dtype.str,
        "compressor": compressor,
        "fill_value": 0,
        "filters": None,
        "order": "C",
    }
    with open(os.path.join(d, ".zarray"), "w") as f:
        json.dump(meta, f)
    grid = [-(-s // c) for s, c in zip(arr.shape, chunks)]
    for cidx in np.ndindex(*grid):
        block = np.zeros(chunks, arr.dtype)
        sl = tuple(slice(i * c, min((i + 1) * c, s)) for i, c, s in zip(cidx, chunks, arr.shape))
        part = arr[sl]
        block[tuple(slice(0, p) for p in part.shape)] = part
        raw = block.tobytes()
        if compressor is not None:
            raw = zlib.compress(raw)
        with open(os.path.join(d, ".".join(map(str, cidx))), "wb") as f:
            f.write(raw)


def test_load_zarr_synthetic(tmp_path):
    root = str(tmp_path / "pusht.zarr")
    rng = np.random.default_rng(0)
    n = 23
    kp = rng.normal(size=(n, 9, 2)).astype(np.float32)
    st = rng.normal(size=(n, 5)).astype(np.float32)
    ac = rng.normal(size=(n, 2)).astype(np.float32)
    zc = {"id": "zlib", "level": 1}
    _write_zarr(root, "data/keypoint", kp, (10, 9, 2), zc)
    _write_zarr(root, "data/state", st, (8, 5), None)
    _write_zarr(root, "data/action", ac, (7, 2), zc)
    _write_zarr(root, "meta/episode_ends", np.array([10, 23], np.int64), (2,), None)
    ds = data.load_zarr(root)
    assert ds.obs.shape == (n, 20)
    np.testing.assert_array_equal(ds.obs[:, :18], kp.reshape(n, -1))
    np.testing.assert_array_equal(ds.obs[:, 18:], st[:, :2])
    np.testing.assert_array_equal(ds.action, ac)
    np.testing.assert_array_equal(ds.state, st)
    np.testing.assert_array_equal(ds.episode_ends, [10, 23])


def test_zarr_missing_codec_error(tmp_path, monkeypatch):
    root = str(tmp_path / "z")
    _write_zarr(root, "a", np.zeros((3,), np.float32), (3,), None)
    meta_p = os.path.join(root, "a", ".zarray")
    m = json.load(open(meta_p))
    m["compressor"] = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1}
    json.dump(m, open(meta_p, "w"))
    monkeypatch.setitem(sys.modules, "numcodecs", None)  # not installed
    with pytest.raises(data.DatasetError, match=r'numcodecs: pip install -e "\.\[zarr\]"'):
        data.read_zarr_array(os.path.join(root, "a"))


def test_zarr_errors_are_dataset_errors(tmp_path):
    root = str(tmp_path / "pusht.zarr")
    os.makedirs(root)
    with pytest.raises(data.DatasetError, match="missing zarr array data/keypoint"):
        data.load_zarr(root)
    _write_zarr(root, "data/keypoint", np.zeros((4, 9, 2), np.float32), (4, 9, 2),
                {"id": "zlib", "level": 1})
    chunk = os.path.join(root, "data", "keypoint", "0.0.0")
    open(chunk, "wb").write(b"garbage")
    with pytest.raises(data.DatasetError, match="cannot decompress this zlib chunk"):
        data.read_zarr_array(os.path.join(root, "data", "keypoint"))
    with pytest.raises(data.DatasetError, match="not a directory"):
        data.load_zarr(str(tmp_path / "nope.zarr"))
