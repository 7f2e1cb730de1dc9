"""Device meshes for sweeps: shard a leading sweep (seed x config) axis and the parallel-env axis.

Everything here is generic over pytrees and works for any number of devices (1 included):

- `make_mesh({"sweep": -1})`, `sweep_env_mesh(n_sweep)`: 1-D or 2-D `jax.sharding.Mesh`.
- `pad_leading` / `unpad_leading`: pad a leading axis to a multiple of the device count (by
  repeating the last entry, so padded points are valid configs whose results are dropped).
- `shard_leading`, `shard_env`, `replicate`: place pytrees with `NamedSharding`s.
- `sweep_map(fn, stacked, *shared, mesh=...)`: `jit(vmap(fn))` over the sweep axis, sharded
  over `mesh[axis]`, padded and unpadded automatically; equals the unsharded `vmap`.
- `sweep_shapes(fn, stacked, *shared, mesh=...)`: the shapes, dtypes and shardings of what
  `sweep_map` returns, without running it (e.g. the template a checkpoint is restored into).
- `init_distributed(...)`: `jax.distributed.initialize` for several hosts (no-op on one).
- `to_host(tree)`: numpy copies, gathering across processes when arrays span hosts.

Inside a function mapped by `sweep_map` over a 2-D mesh, code can constrain its own env
batch with `jax.lax.with_sharding_constraint(x, NamedSharding(mesh, P("env")))` (what
`wpjax.evaluate.make_rollout(mesh=..., env_axis="env")` does); `vmap(spmd_axis_name="sweep")`
prepends the sweep axis, so the result is sharded over both axes.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

PyTree = Any


def init_distributed(
    *,
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: Sequence[int] | None = None,
) -> bool:
    """Initialise jax.distributed for multi-host runs; returns True if it initialised.

    With no arguments it initialises only when the usual cluster variables are set
    (`JAX_COORDINATOR_ADDRESS` / `JAX_NUM_PROCESSES` / `JAX_PROCESS_ID`, or a SLURM/TPU
    environment that jax auto-detects when `WPJAX_DISTRIBUTED=1`); on a single host it is a no-op.
    """
    coordinator_address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    auto = os.environ.get("WPJAX_DISTRIBUTED") == "1"
    if coordinator_address is None and not auto:
        return False
    if num_processes is not None and num_processes <= 1 and not auto:
        return False
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
    )
    return True


def make_mesh(
    axes: Mapping[str, int] | Sequence[tuple[str, int]] = (("sweep", -1),),
    *,
    devices: Sequence[Any] | None = None,
) -> Mesh:
    """Mesh over `devices` (default all) with named axis sizes; one size may be -1 (the rest)."""
    items = list(axes.items()) if isinstance(axes, Mapping) else list(axes)
    if not items:
        raise ValueError("axes must name at least one mesh axis")
    devs = list(jax.devices() if devices is None else devices)
    n = len(devs)
    sizes = [int(s) for _, s in items]
    if sizes.count(-1) > 1:
        raise ValueError(f"axes: at most one size may be -1, got {items}")
    known = math.prod(s for s in sizes if s != -1)
    if known <= 0 or n % known:
        raise ValueError(f"axes sizes {items} do not divide the device count {n}")
    sizes = [n // known if s == -1 else s for s in sizes]
    if math.prod(sizes) != n:
        raise ValueError(f"axes sizes {dict(zip([a for a, _ in items], sizes))} != {n} devices")
    arr = np.array(devs, dtype=object).reshape(sizes)
    return Mesh(arr, tuple(a for a, _ in items))


def sweep_env_mesh(
    n_sweep: int, *, devices: Sequence[Any] | None = None, names: tuple[str, str] = ("sweep", "env")
) -> Mesh:
    """2-D (sweep, env) mesh: sweep axis = gcd(n_sweep, n_devices) devices, env axis the rest.

    Many sweep points -> all devices on the sweep axis (no padding waste); few sweep points
    (e.g. 1 config, 8 GPUs) -> the env batch is split over the remaining devices.
    """
    if n_sweep < 1:
        raise ValueError(f"n_sweep must be >= 1, got {n_sweep}")
    n = len(jax.devices() if devices is None else devices)
    s = math.gcd(n_sweep, n)
    return make_mesh(((names[0], s), (names[1], n // s)), devices=devices)


def _leading(tree: PyTree, name: str = "tree") -> int:
    leaves = jax.tree.leaves(tree)
    if not leaves:
        raise ValueError(f"{name} must hold at least one array")
    sizes = {int(np.shape(x)[0]) if np.ndim(x) else -1 for x in leaves}
    if len(sizes) != 1 or -1 in sizes:
        raise ValueError(f"{name} leaves must share one leading (sweep) axis, got sizes {sizes}")
    return sizes.pop()


def padded_size(n: int, multiple: int) -> int:
    """Smallest multiple of `multiple` that is >= n."""
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    return -(-n // multiple) * multiple


def pad_leading(tree: PyTree, multiple: int) -> tuple[PyTree, int]:
    """(n, ...) leaves -> ((padded_size(n, multiple), ...) leaves, n), repeating the last row."""
    n = _leading(tree)
    m = padded_size(n, multiple)
    if m == n:
        return tree, n

    def pad(x):
        xp = jnp if isinstance(x, jax.Array) else np
        x = xp.asarray(x)
        return xp.concatenate([x, xp.repeat(x[-1:], m - n, axis=0)], axis=0)

    return jax.tree.map(pad, tree), n


def unpad_leading(tree: PyTree, n: int) -> PyTree:
    """Keep the first n rows of every leaf."""
    return jax.tree.map(lambda x: x[:n], tree)


def _put(x: Any, sharding: NamedSharding) -> jax.Array:
    if jax.process_count() > 1:
        arr = np.asarray(x)
        return jax.make_array_from_callback(arr.shape, sharding, lambda idx: arr[idx])
    return jax.device_put(x, sharding)


def shard_leading(tree: PyTree, mesh: Mesh, axis: str | tuple[str, ...] = "sweep") -> PyTree:
    """Place every leaf with its leading axis sharded over `mesh[axis]` (rest replicated)."""
    names = axis if isinstance(axis, tuple) else (axis,)
    for a in names:
        if a not in mesh.shape:
            raise ValueError(f"axis {a!r} is not an axis of mesh {dict(mesh.shape)}")
    size = math.prod(mesh.shape[a] for a in names)
    n = _leading(tree)
    if n % size:
        raise ValueError(
            f"leading axis {n} must be a multiple of mesh{list(names)} = {size}; use pad_leading"
        )
    sh = NamedSharding(mesh, P(axis))
    return jax.tree.map(lambda x: _put(x, sh), tree)


def shard_env(
    tree: PyTree, mesh: Mesh, *, env_axis: str = "env", sweep_axis: str | None = None
) -> PyTree:
    """Env batches: (n_envs, ...) -> P(env_axis), or (n_sweep, n_envs, ...) -> P(sweep, env)."""
    spec = P(env_axis) if sweep_axis is None else P(sweep_axis, env_axis)
    for a in (env_axis, sweep_axis):
        if a is not None and a not in mesh.shape:
            raise ValueError(f"axis {a!r} is not an axis of mesh {dict(mesh.shape)}")
    k = 0 if sweep_axis is None else 1
    for x in jax.tree.leaves(tree):
        if np.ndim(x) <= k or np.shape(x)[k] % mesh.shape[env_axis]:
            raise ValueError(
                f"env axis (dim {k}) of shape {np.shape(x)} must be a multiple of "
                f"mesh[{env_axis!r}] = {mesh.shape[env_axis]}"
            )
    sh = NamedSharding(mesh, spec)
    return jax.tree.map(lambda x: _put(x, sh), tree)


def replicate(tree: PyTree, mesh: Mesh) -> PyTree:
    """Place every leaf fully replicated on all devices of `mesh`."""
    sh = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: _put(x, sh), tree)


def to_host(tree: PyTree) -> PyTree:
    """numpy copies of every leaf; gathers across processes for arrays that span hosts."""

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(get, tree)


_SWEEP_CACHE: dict[tuple, Callable[..., PyTree]] = {}


def _compiled(fn: Callable[..., PyTree], mesh: Mesh | None, axis: str, n_shared: int):
    """jit(vmap(fn)) for this (fn, mesh, axis, n_shared), built once and cached."""
    k = (fn, id(mesh), axis, n_shared)
    hit = _SWEEP_CACHE.get(k)
    if hit is not None:
        return hit
    in_axes = (0,) + (None,) * n_shared
    if mesh is None:
        c = jax.jit(jax.vmap(fn, in_axes=in_axes))
    else:
        c = jax.jit(jax.vmap(fn, in_axes=in_axes, spmd_axis_name=axis),
                    out_shardings=NamedSharding(mesh, P(axis)))
    if len(_SWEEP_CACHE) > 64:
        _SWEEP_CACHE.clear()
    _SWEEP_CACHE[k] = c
    return c


def sweep_map(
    fn: Callable[..., PyTree],
    stacked: PyTree,
    *shared: Any,
    mesh: Mesh | None = None,
    axis: str = "sweep",
) -> PyTree:
    """`vmap(fn)` over the leading axis of `stacked` (shared args broadcast) -> stacked outputs.

    stacked: (n_sweep, ...) leaves; outputs (n_sweep, ...). With `mesh`, the sweep axis is padded
    to a multiple of `mesh[axis]`, sharded over it, run as one jitted program and unpadded.
    The compiled program is cached per `fn` object: define `fn` once and call repeatedly.
    """
    n = _leading(stacked, "stacked")
    if mesh is None:
        return _compiled(fn, None, axis, len(shared))(stacked, *shared)
    if axis not in mesh.shape:
        raise ValueError(f"axis {axis!r} is not an axis of mesh {dict(mesh.shape)}")
    padded, n = pad_leading(stacked, mesh.shape[axis])
    padded = shard_leading(padded, mesh, axis)
    shared = replicate(shared, mesh) if shared else shared
    out = _compiled(fn, mesh, axis, len(shared))(padded, *shared)
    return unpad_leading(out, n)


def sweep_shapes(
    fn: Callable[..., PyTree],
    stacked: PyTree,
    *shared: Any,
    mesh: Mesh | None = None,
    axis: str = "sweep",
) -> PyTree:
    """ShapeDtypeStructs of `sweep_map(fn, stacked, *shared, mesh=mesh, axis=axis)`, traced only.

    With `mesh`, `stacked`'s leading axis must be a multiple of `mesh[axis]` (as after
    `pad_leading`; then `sweep_map` returns no padding) and every output carries the sharding
    `sweep_map` gives it, `NamedSharding(mesh, P(axis))`; without, no sharding (the default
    device).
    """
    n = _leading(stacked, "stacked")
    out = jax.eval_shape(jax.vmap(fn, in_axes=(0,) + (None,) * len(shared)), stacked, *shared)
    if mesh is None:
        return out
    if axis not in mesh.shape:
        raise ValueError(f"axis {axis!r} is not an axis of mesh {dict(mesh.shape)}")
    if n % mesh.shape[axis]:
        raise ValueError(f"stacked's leading axis {n} must be a multiple of mesh[{axis!r}] = "
                         f"{mesh.shape[axis]}; use pad_leading")
    sh = NamedSharding(mesh, P(axis))
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), out)
