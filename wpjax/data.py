"""Demonstration datasets: episodes, window sampling, min/max normaliser, dataset files.

In-memory layout (as Diffusion Policy's replay buffer): all episodes concatenated along the
first axis, `episode_ends` holds the exclusive end index of every episode.

Every problem with a dataset (a file that cannot be read, missing keys, inconsistent arrays)
raises `DatasetError` (a ValueError) with a one-line message naming the file or array and the
fix. Reading DP's zarr with its default blosc compressor needs the `zarr` extra
(`pip install -e ".[zarr]"`: numcodecs).

Window sampling follows DP's `SequenceSampler`: for an episode of length L, every window start
`s` in `[-pad_before, L - horizon + pad_after]` gives one window; frames outside the episode
repeat the first / last frame. The index table is precomputed with numpy; sampling draws rows
with `jax.random` and gathers with clipping, so it runs inside `jit`.
"""

from __future__ import annotations

import bz2
import gzip
import json
import lzma
import os
import zipfile
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from wpjax.errors import DatasetError

__all__ = [
    "DatasetError",
    "EpisodeDataset",
    "Batch",
    "Normalizer",
    "WindowIndex",
    "make_window_index",
    "gather_windows",
    "sample_batch",
    "fit_normalizer",
    "split_episodes",
    "save_npz",
    "load_npz",
    "load_zarr",
    "read_zarr_array",
    "validate_arrays",
]


# ----------------------------------------------------------------------------- dataset


def validate_arrays(
    obs: np.ndarray, action: np.ndarray, episode_ends: np.ndarray, state: np.ndarray | None
) -> None:
    """Raise DatasetError on inconsistent dataset arrays: obs (N,D), action (N,A), ends (E,)."""
    if obs.ndim != 2:
        raise DatasetError(f"obs must have shape (N, obs_dim), got {obs.shape}")
    if action.ndim != 2:
        raise DatasetError(f"action must have shape (N, action_dim), got {action.shape}")
    n = obs.shape[0]
    if action.shape[0] != n:
        raise DatasetError(f"action has {action.shape[0]} rows but obs has {n} (shape mismatch)")
    if state is not None and (state.ndim != 2 or state.shape[0] != n):
        raise DatasetError(f"state must have shape (N={n}, state_dim), got {state.shape}")
    if episode_ends.ndim != 1 or episode_ends.shape[0] == 0:
        raise DatasetError(
            f"episode_ends must have shape (E,) with E >= 1, got {episode_ends.shape}")
    if not np.issubdtype(episode_ends.dtype, np.integer):
        raise DatasetError(f"episode_ends must be integers, got dtype {episode_ends.dtype}")
    if np.any(np.diff(episode_ends) <= 0) or episode_ends[0] <= 0:
        raise DatasetError("episode_ends must be strictly increasing and positive")
    if int(episode_ends[-1]) != n:
        raise DatasetError(f"episode_ends[-1] = {int(episode_ends[-1])} must equal N = {n}")
    for name, x in (("obs", obs), ("action", action), ("state", state)):
        if x is not None and not np.isfinite(x).all():
            raise DatasetError(f"{name} contains {int((~np.isfinite(x)).sum())} NaN/inf values")


@struct.dataclass
class EpisodeDataset:
    """Episodes concatenated: obs (N, D), action (N, A), episode_ends (E,), state (N, S) | None."""

    obs: np.ndarray
    action: np.ndarray
    episode_ends: np.ndarray
    state: np.ndarray | None = None
    meta: str = struct.field(pytree_node=False, default="{}")

    @classmethod
    def create(
        cls,
        obs: Any,
        action: Any,
        episode_ends: Any,
        state: Any = None,
        meta: dict | str | None = None,
    ) -> EpisodeDataset:
        """Validated constructor (float32 / int64 copies): obs (N,D), action (N,A), ends (E,)."""
        obs = np.asarray(obs, np.float32)
        action = np.asarray(action, np.float32)
        ends = np.asarray(episode_ends)
        if np.issubdtype(ends.dtype, np.floating):
            if not np.all(ends == np.round(ends)):
                raise DatasetError("episode_ends must be integers")
            ends = ends.astype(np.int64)
        ends = ends.astype(np.int64) if np.issubdtype(ends.dtype, np.integer) else ends
        state = None if state is None else np.asarray(state, np.float32)
        validate_arrays(obs, action, ends, state)
        meta_s = json.dumps(meta or {}, sort_keys=True) if not isinstance(meta, str) else meta
        return cls(obs=obs, action=action, episode_ends=ends, state=state, meta=meta_s)

    @property
    def n_episodes(self) -> int:
        """Number of episodes E."""
        return int(np.shape(self.episode_ends)[0])

    @property
    def obs_dim(self) -> int:
        """Observation width D."""
        return int(np.shape(self.obs)[1])

    @property
    def action_dim(self) -> int:
        """Action width A."""
        return int(np.shape(self.action)[1])

    @property
    def episode_starts(self) -> np.ndarray:
        """(E,) inclusive start index of each episode."""
        ends = np.asarray(self.episode_ends)
        return np.concatenate([[0], ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        """(E,) length of each episode."""
        return np.asarray(self.episode_ends) - self.episode_starts

    def meta_dict(self) -> dict:
        """Metadata as a dict."""
        return json.loads(self.meta)

    def select_episodes(self, idx: Any) -> EpisodeDataset:
        """Sub-dataset of the episodes `idx` (E',) in the given order."""
        idx = np.asarray(idx, np.int64)
        if idx.ndim != 1 or idx.size == 0:
            raise ValueError(f"idx must be a non-empty (E',) index array, got shape {idx.shape}")
        if idx.min() < 0 or idx.max() >= self.n_episodes:
            raise ValueError(f"idx out of range [0, {self.n_episodes})")
        starts, ends = self.episode_starts, np.asarray(self.episode_ends)
        rows = np.concatenate([np.arange(starts[i], ends[i]) for i in idx])
        new_ends = np.cumsum(ends[idx] - starts[idx])
        st = None if self.state is None else np.asarray(self.state)[rows]
        return EpisodeDataset(
            obs=np.asarray(self.obs)[rows],
            action=np.asarray(self.action)[rows],
            episode_ends=new_ends.astype(np.int64),
            state=st,
            meta=self.meta,
        )


@struct.dataclass
class Batch:
    """A batch of windows: obs (B, T, D), action (B, T, A)."""

    obs: jax.Array
    action: jax.Array


def split_episodes(
    dataset: EpisodeDataset, val_fraction: float, *, seed: int = 0
) -> tuple[EpisodeDataset, EpisodeDataset | None]:
    """Split by episode (deterministic from `seed`) -> (train, val | None when no val episode)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    e = dataset.n_episodes
    n_val = int(round(e * val_fraction))
    if val_fraction > 0 and n_val == 0 and e > 1:
        n_val = 1
    n_val = min(n_val, e - 1)
    if n_val == 0:
        return dataset, None
    perm = np.random.default_rng(seed).permutation(e)
    val_idx, train_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    return dataset.select_episodes(train_idx), dataset.select_episodes(val_idx)


# ----------------------------------------------------------------------------- windows


@struct.dataclass
class WindowIndex:
    """Window table: rows (M, 3) int32 = [start (absolute, may be padded), ep_start, ep_end]."""

    rows: jax.Array
    horizon: int = struct.field(pytree_node=False, default=1)

    @property
    def n_windows(self) -> int:
        """Number of windows M."""
        return int(self.rows.shape[0])


def make_window_index(
    episode_ends: Any, horizon: int, pad_before: int = 0, pad_after: int = 0
) -> WindowIndex:
    """All windows of `horizon` frames per episode (DP SequenceSampler) -> WindowIndex (M, 3)."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if not 0 <= pad_before < horizon or not 0 <= pad_after < horizon:
        raise ValueError(
            f"pad_before/pad_after must be in [0, horizon-1], got {pad_before}, {pad_after}"
        )
    ends = np.asarray(episode_ends, np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    rows = []
    for s0, e0 in zip(starts, ends):
        length = e0 - s0
        lo, hi = -pad_before, length - horizon + pad_after
        if hi < lo:
            continue
        st = np.arange(lo, hi + 1) + s0
        rows.append(np.stack([st, np.full_like(st, s0), np.full_like(st, e0)], axis=1))
    if not rows:
        raise ValueError(
            f"no window of horizon {horizon} fits any episode (pad_before={pad_before}, "
            f"pad_after={pad_after}); episodes are too short"
        )
    return WindowIndex(rows=jnp.asarray(np.concatenate(rows), jnp.int32), horizon=horizon)


def gather_windows(index: WindowIndex, arrays: Any, which: jax.Array) -> Any:
    """Gather windows `which` (B,) from every (N, C) leaf of `arrays` -> (B, horizon, C) leaves."""
    r = index.rows[which]
    t = r[:, :1] + jnp.arange(index.horizon)[None, :]
    t = jnp.clip(t, r[:, 1:2], r[:, 2:3] - 1)
    return jax.tree.map(lambda x: jnp.asarray(x)[t], arrays)


def sample_batch(
    index: WindowIndex, obs: jax.Array, action: jax.Array, batch_size: int, *, key: jax.Array
) -> Batch:
    """Uniformly sample `batch_size` windows (jittable) -> Batch obs (B,H,D), action (B,H,A)."""
    which = jax.random.randint(key, (batch_size,), 0, index.rows.shape[0])
    o, a = gather_windows(index, (obs, action), which)
    return Batch(obs=o, action=a)


# ----------------------------------------------------------------------------- normaliser


@struct.dataclass
class Normalizer:
    """Per-dimension affine map to [-1, 1]: y = x * scale + offset; scale, offset (C,)."""

    scale: jax.Array
    offset: jax.Array

    def normalize(self, x: jax.Array) -> jax.Array:
        """(..., C) env units -> (..., C) in [-1, 1]."""
        return x * self.scale + self.offset

    def unnormalize(self, y: jax.Array) -> jax.Array:
        """(..., C) normalised -> (..., C) env units."""
        return (y - self.offset) / self.scale


def fit_normalizer(x: Any, range_eps: float = 1e-4) -> Normalizer:
    """Min/max normaliser of data (N, C) to [-1, 1]; constant dims (range < eps) map to 0."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"x must have shape (N, C) with N >= 1, got {x.shape}")
    lo, hi = x.min(0), x.max(0)
    rng = hi - lo
    const = rng < range_eps
    rng = np.where(const, 2.0, rng)
    scale = 2.0 / rng
    offset = -1.0 - scale * lo
    offset = np.where(const, -lo, offset)  # constant dims -> 0 (as DP)
    f32 = jnp.float32
    return Normalizer(scale=jnp.asarray(scale, f32), offset=jnp.asarray(offset, f32))


# ----------------------------------------------------------------------------- files


_REQUIRED = ("obs", "action", "episode_ends")


def save_npz(path: str | os.PathLike, dataset: EpisodeDataset) -> None:
    """Write `dataset` as one .npz (keys obs, action, episode_ends, [state], meta JSON)."""
    arrays = {
        "obs": np.asarray(dataset.obs, np.float32),
        "action": np.asarray(dataset.action, np.float32),
        "episode_ends": np.asarray(dataset.episode_ends, np.int64),
        "meta": np.asarray(dataset.meta),
    }
    if dataset.state is not None:
        arrays["state"] = np.asarray(dataset.state, np.float32)
    tmp = f"{os.fspath(path)}.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


_REMAKE = "re-create it (wpjax.data.save_npz, or collect the demos again)"


def _npz_problem(path: str) -> str:
    """Why `path` is not a readable .npz, in a few words."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as e:
        return e.strerror or type(e).__name__
    if not head:
        return "the file is empty"
    if head[:2] != b"PK":
        return "it is not a .npz (zip) file"
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
        return f"it is truncated or damaged ({' '.join(str(e).split())})"
    return f"its member {bad} is damaged" if bad else "it cannot be decoded"


def load_npz(path: str | os.PathLike) -> EpisodeDataset:
    """Read a dataset .npz written by `save_npz` (DatasetError naming the file and the fix)."""
    where = os.fspath(path)
    if not os.path.exists(where):
        raise DatasetError(f"dataset file {where!r} does not exist: check the path, or collect "
                           "the demos first")
    if os.path.isdir(where):
        raise DatasetError(f"dataset file {where!r} is a directory (a zarr store? use "
                           "wpjax.data.load_zarr)")
    try:
        f = np.load(where, allow_pickle=False)
    except Exception:  # numpy raises BadZipFile, a pickle ValueError, OSError, EOFError, ...
        raise DatasetError(f"cannot read dataset file {where!r}: {_npz_problem(where)}; "
                           f"{_REMAKE}") from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise DatasetError(f"dataset file {where!r} holds a single array (.npy), not a dataset "
                           f".npz; {_REMAKE}")
    with f:
        missing = [k for k in _REQUIRED if k not in f.files]
        if missing:
            raise DatasetError(f"dataset file {where!r} lacks keys {missing} (has "
                               f"{sorted(f.files)}): not written by save_npz; {_REMAKE}")
        arrays = {}
        for k in (*_REQUIRED, "state", "meta"):
            if k not in f.files:
                continue
            try:
                arrays[k] = f[k]
            except Exception:  # a damaged member: BadZipFile (CRC), zlib.error, EOFError, ...
                raise DatasetError(f"cannot read {k!r} of dataset file {where!r}: "
                                   f"{_npz_problem(where)}; {_REMAKE}") from None
        meta = str(arrays["meta"]) if "meta" in arrays else "{}"
        try:
            json.loads(meta)
        except json.JSONDecodeError as e:
            raise DatasetError(f"dataset file {where!r}: meta is not JSON ({e}); "
                               f"{_REMAKE}") from None
        try:
            return EpisodeDataset.create(arrays["obs"], arrays["action"],
                                         arrays["episode_ends"], arrays.get("state"), meta)
        except (DatasetError, ValueError, TypeError) as e:
            raise DatasetError(f"dataset file {where!r}: {e}; {_REMAKE}") from None


_ZARR_EXTRA = 'pip install -e ".[zarr]" (or pip install numcodecs)'


def _decompress(buf: bytes, compressor: dict | None, where: str) -> bytes:
    if compressor is None:
        return buf
    cid = compressor.get("id")
    plain = {"zlib": zlib.decompress, "gzip": gzip.decompress, "bz2": bz2.decompress,
             "lzma": lzma.decompress}
    try:
        if cid in plain:
            return plain[cid](buf)
        try:
            import numcodecs  # type: ignore[import-not-found]
        except ImportError:
            raise DatasetError(f"{where}: zarr compressor {cid!r} needs the package numcodecs: "
                               f"{_ZARR_EXTRA}") from None
        return bytes(numcodecs.get_codec(compressor).decode(buf))
    except DatasetError:
        raise
    except Exception as e:  # zlib.error, lzma.LZMAError, OSError, a numcodecs error, ...
        raise DatasetError(f"{where}: cannot decompress this {cid} chunk "
                           f"({' '.join(str(e).split())}): the store is damaged; copy it "
                           "again") from None


def read_zarr_array(path: str | os.PathLike) -> np.ndarray:
    """Read one zarr v2 array directory (.zarray + chunk files) with numpy -> ndarray."""
    path = os.fspath(path)
    meta_path = os.path.join(path, ".zarray")
    try:
        with open(meta_path) as fh:
            meta = json.load(fh)
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: not a zarr v2 array (cannot read .zarray: {e})") from None
    if meta.get("zarr_format") != 2:
        raise DatasetError(f"{path}: only zarr_format 2 is supported, got "
                           f"{meta.get('zarr_format')}")
    if meta.get("filters"):
        raise DatasetError(f"{path}: zarr filters {meta['filters']} are not supported")
    try:
        shape, chunks = tuple(meta["shape"]), tuple(meta["chunks"])
        dtype = np.dtype(meta["dtype"])
    except (KeyError, TypeError) as e:
        raise DatasetError(f"{path}: .zarray lacks a valid shape/chunks/dtype ({e})") from None
    order = meta.get("order", "C")
    sep = meta.get("dimension_separator", ".")
    fill = meta.get("fill_value")
    out = np.full(shape, 0 if fill is None else fill, dtype=dtype)
    grid = [(-(-s // c)) if c else 0 for s, c in zip(shape, chunks)]
    for cidx in np.ndindex(*grid):
        name = sep.join(str(i) for i in cidx) if cidx else "0"
        fpath = os.path.join(path, name)
        if not os.path.exists(fpath):
            continue
        with open(fpath, "rb") as fh:
            raw = _decompress(fh.read(), meta.get("compressor"), f"{path}/{name}")
        expect = int(np.prod(chunks)) * dtype.itemsize
        if len(raw) != expect:
            raise DatasetError(f"{path}/{name}: chunk has {len(raw)} bytes, expected {expect} "
                               "(the store is damaged; copy it again)")
        block = np.frombuffer(raw, dtype=dtype).reshape(chunks, order=order)
        sl = tuple(slice(i * c, min((i + 1) * c, s)) for i, c, s in zip(cidx, chunks, shape))
        out[sl] = block[tuple(slice(0, s.stop - s.start) for s in sl)]
    return out


def load_zarr(path: str | os.PathLike) -> EpisodeDataset:
    """Load DP's `pusht_cchi_v7_replay.zarr`: obs = [keypoint (N,9*2) flat, agent xy] (N,20)."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise DatasetError(f"zarr path {path!r} is not a directory (a zarr store is one)")
    arrays = {}
    for name in ("data/keypoint", "data/state", "data/action", "meta/episode_ends"):
        sub = os.path.join(path, *name.split("/"))
        if not os.path.isdir(sub):
            raise DatasetError(f"{path}: missing zarr array {name} (not DP's Push-T replay "
                               "store?)")
        arrays[name] = read_zarr_array(sub)
    keypoint, state = arrays["data/keypoint"], arrays["data/state"]
    n = keypoint.shape[0]
    if state.ndim != 2 or state.shape[1] < 2 or state.shape[0] != n:
        raise DatasetError(f"{path}: data/state must be (N={n}, >=2), got {state.shape}")
    obs = np.concatenate([keypoint.reshape(n, -1), state[:, :2]], axis=1)
    meta = {"source": "diffusion_policy zarr", "path": os.path.basename(path)}
    try:
        return EpisodeDataset.create(obs, arrays["data/action"],
                                     arrays["meta/episode_ends"].astype(np.int64), state, meta)
    except DatasetError as e:
        raise DatasetError(f"{path}: {e}") from None
