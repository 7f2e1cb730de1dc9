"""Pytree helpers that every layer may use (no other wpjax imports)."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def param_count(tree: Any) -> int:
    """Total number of scalars in a pytree of arrays (or of `jax.ShapeDtypeStruct`s, e.g. from
    `jax.eval_shape(module.init, ...)`); 0 for an empty tree."""
    return int(sum(int(np.prod(np.shape(x), dtype=np.int64)) for x in jax.tree.leaves(tree)))
