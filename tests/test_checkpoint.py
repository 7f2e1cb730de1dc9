"""wpjax.checkpoint: damaged steps are detected (truncated, flipped, garbage) and skipped."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import checkpoint, errors


def tree(seed):
    rng = np.random.default_rng(seed)
    return {"w": jnp.asarray(rng.normal(size=(64, 256)), jnp.float32),
            "opt": {"mu": jnp.asarray(rng.normal(size=(300,)), jnp.float32),
                    "count": jnp.asarray(seed, jnp.int32)}}


def biggest_file(d):
    files = [os.path.join(r, f) for r, _, fs in os.walk(d) for f in fs]
    return max(files, key=os.path.getsize)


def same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture()
def store(tmp_path):
    s = checkpoint.CheckpointStore(tmp_path / "ckpt")
    s.save(10, tree(1), {"note": "ten"})
    s.save(20, tree(2), {"note": "twenty"})
    return s


def test_round_trip_and_meta(store):
    r = store.restore(20, tree(0))
    same(r.state, tree(2))
    assert r.step == 20 and r.meta["note"] == "twenty" and store.steps() == [10, 20]
    assert [c[0] for c in r.meta["checksums"]] == ["['opt']['count']", "['opt']['mu']", "['w']"]


def _corrupt(path, how):
    n = os.path.getsize(path)
    if how == "truncate":
        with open(path, "r+b") as fh:
            fh.truncate(n // 2)
    elif how == "flip":
        with open(path, "r+b") as fh:
            fh.seek(n // 2)
            raw = fh.read(64)
            fh.seek(n // 2)
            fh.write(bytes(b ^ 0xFF for b in raw))
    else:
        with open(path, "wb") as fh:
            fh.write(np.random.default_rng(0).bytes(n))


@pytest.mark.parametrize("how", ["truncate", "flip", "garbage"])
def test_damaged_newest_step_falls_back_with_one_warning(store, how):
    _corrupt(biggest_file(os.path.join(store.path(20), "state")), how)
    with pytest.raises(checkpoint.CorruptCheckpoint) as e:
        store.restore(20, tree(0))
    assert "\n" not in str(e.value) and "its file state/" in str(e.value)
    with pytest.warns(checkpoint.CheckpointWarning, match="20 is damaged") as w:
        r = store.restore_newest(tree(0), set_aside=True)
    assert len(w) == 1 and "\n" not in str(w[0].message)
    assert r.step == 10
    same(r.state, tree(1))
    assert store.steps() == [10] and os.path.isdir(store.path(20) + ".corrupt")


def test_flipped_bytes_load_silently_without_the_checksums(store):
    """The reason for the checksums: orbax itself reads flipped bytes back as numbers."""
    import orbax.checkpoint as ocp

    _corrupt(biggest_file(os.path.join(store.path(20), "state")), "flip")
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ck:
        out = ck.restore(store.path(20), args=ocp.args.Composite(
            state=ocp.args.StandardRestore(checkpoint._abstract(tree(0)))))
    assert not np.array_equal(np.asarray(out["state"]["w"]), np.asarray(tree(2)["w"]))
    with pytest.raises(checkpoint.CorruptCheckpoint, match="differs from its checksum"):
        store.read_meta(20)


def test_decoded_arrays_are_checked_too(store, monkeypatch):
    """Files intact but an array decoding to other values (a reader bug): the array hash."""
    real = checkpoint.tree_checksums
    monkeypatch.setattr(checkpoint, "tree_checksums",
                        lambda t: [c[:3] + ["0" * 64] if c[0] == "['w']" else c for c in real(t)])
    with pytest.raises(checkpoint.CorruptCheckpoint, match=r"checksum of \['w'\] differs"):
        store.restore(20, tree(0))


def test_tampered_meta_and_other_arrays(store):
    meta_dir = os.path.join(store.path(20), "meta")
    f = biggest_file(meta_dir)
    text = open(f).read().replace("twenty", "thirty")
    open(f, "w").write(text)
    with pytest.raises(checkpoint.CorruptCheckpoint, match="meta/metadata differs"):
        store.read_meta(20)
    store._commit(store.path(20))  # files re-hashed: the meta's own hash still sees it
    with pytest.raises(checkpoint.CorruptCheckpoint, match="own checksum"):
        store.read_meta(20)
    other = {"w": jnp.zeros((64, 255)), "opt": tree(0)["opt"]}
    with pytest.raises(errors.CheckpointError, match="not the ones this code builds"):
        store.restore(10, other)
    os.remove(os.path.join(store.path(10), "state", "_METADATA"))
    with pytest.raises(checkpoint.CorruptCheckpoint, match="_METADATA is missing"):
        store.read_meta(10)


def test_partial_saves_are_invisible_and_cleaned(store, monkeypatch):
    real = store._write

    def killed(target, state, meta):  # the process dies inside orbax's save, before its rename
        real(target + ".orbax-checkpoint-tmp-123", state, meta)
        raise KeyboardInterrupt

    monkeypatch.setattr(store, "_write", killed)
    with pytest.raises(KeyboardInterrupt):
        store.save(30, tree(3), {})
    monkeypatch.setattr(store, "_write", real)

    def no_commit(target):  # dies after orbax's rename, before commit.json
        raise KeyboardInterrupt

    monkeypatch.setattr(store, "_commit", no_commit)
    with pytest.raises(KeyboardInterrupt):
        store.save(40, tree(4), {})
    assert os.path.isdir(store.path(40))
    assert store.steps() == [10, 20]
    assert store.clean_partial() == ["30.orbax-checkpoint-tmp-123", "40"]
    assert sorted(os.listdir(store.directory)) == ["10", "20"]


def test_retain_keeps_newest_and_best(tmp_path):
    s = checkpoint.CheckpointStore(tmp_path)
    for step in (1, 2, 3, 4, 5):
        s.save(step, {"x": jnp.full((2,), step)}, {})
    values = {1: 0.5, 2: 0.1, 3: float("nan"), 4: 0.3, 5: 0.9}
    assert s.retain(keep_last=2, keep_best=1, values=values) == [1, 3]
    assert s.steps() == [2, 4, 5]
    assert s.retain(keep_last=1, keep_best=0, values=values) == [2, 4]
    assert s.steps() == [5]
