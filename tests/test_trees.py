"""wpjax.trees: the parameter count, on arrays, shape structs and a real Flax module."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wpjax.trees import param_count


def test_param_count_sums_every_leaf():
    tree = {"w": jnp.ones((3, 4)), "b": [jax.ShapeDtypeStruct((5,), jnp.float32), np.float32(1)]}
    assert param_count(tree) == 12 + 5 + 1
    assert param_count({}) == 0 and param_count(None) == 0
    dense = jax.eval_shape(nn.Dense(7).init, jax.random.key(0), jnp.ones((2, 3)))
    assert param_count(dense) == 3 * 7 + 7  # kernel and bias, from shapes alone
