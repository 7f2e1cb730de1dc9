"""Dropout masks drawn site by site from one key, as counter-based threefry words.

Flax's `nn.Dropout` derives a key per call site (`make_rng`: a threefry hash of the module
path) and then draws that site's bits (a second threefry call). On the CPU each threefry call
lowers to a loop of 5 rounds (JAX's rolled CPU lowering), so a network with a hundred
dropout sites runs a thousand small loop iterations per step. A `DropoutStream` draws every
site of one network call from one key instead: site `i` of stream `group` gets the threefry
words at 64-bit counters `group * 2**32 + offset_i + j`, `j < size_i`, where the offsets are
assigned in call order. The words are computed by `threefry2x32`, the same Threefry-2x32
function as `jax.random.bits`, written out unrolled: it fuses into the op that applies the
mask (as JAX's own GPU lowering does), with no loop on any backend.

`group` may be traced (e.g. a level index inside `lax.scan`): the offsets within a group are
static, fixed when the site is traced, and a scanned body gets the same masks as the same
body unrolled with the same group numbers.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x: jax.Array, r: int) -> jax.Array:
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def threefry2x32(
    k1: jax.Array, k2: jax.Array, x1: jax.Array, x2: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Threefry-2x32 (20 rounds) of counters `(x1, x2)` under key `(k1, k2)`, all uint32.

    Keys are scalars (or broadcast against the counters); returns two uint32 arrays of the
    counters' shape. The same function as `jax.extend.random.threefry_2x32` (tested equal),
    as straight-line arithmetic.
    """
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x = [x1 + ks[0], x2 + ks[1]]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x[0] = x[0] + x[1]
            x[1] = x[0] ^ _rotl(x[1], r)
        x[0] = x[0] + ks[(i + 1) % 3]
        x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x[0], x[1]


def key_words(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The two uint32 words of a threefry key (raw `(2,)` uint32 or a typed key)."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    if key.shape != (2,) or key.dtype != jnp.uint32:
        raise ValueError(f"key must be a threefry key (uint32 words of shape (2,) or a typed "
                         f"key holding them), got {key.dtype}{list(key.shape)}")
    return key[0], key[1]


class DropoutStream:
    """The dropout sites of one network call: `drop(x, rate)` masks `x` with the next words.

    `key`: a threefry key (raw or typed), usually `make_rng("dropout")` of the network;
    `group`: uint32 scalar (static or traced), the counter block of this stream. Site by
    site, `drop` applies inverted dropout as `nn.Dropout` (kept values scaled by
    1 / (1 - rate)); an element is kept when its word is >= rate * 2**32 (probability
    1 - rate to within 2**-32). Rate 0 allocates no words and returns `x`.

    A stream is a trace-time object: create it inside the traced function that uses it.
    """

    def __init__(self, key: jax.Array, group: int | jax.Array = 0) -> None:
        self.k1, self.k2 = key_words(key)
        self.group = jnp.asarray(group, jnp.uint32)
        self.offset = 0

    def words(self, shape: tuple[int, ...]) -> jax.Array:
        """The next `prod(shape)` words of the stream as uint32 of `shape`."""
        n = int(np.prod(shape, dtype=np.int64))
        if self.offset + n > 2**32:
            raise ValueError(f"a dropout stream holds at most 2**32 words, {self.offset + n} "
                             "asked: give each level or block its own group")
        lo = jnp.uint32(self.offset) + jax.lax.iota(jnp.uint32, n)
        self.offset += n
        hi = jnp.broadcast_to(self.group, lo.shape)
        w1, w2 = threefry2x32(self.k1, self.k2, hi, lo)
        return (w1 ^ w2).reshape(shape)

    def drop(self, x: jax.Array, rate: float) -> jax.Array:
        """Inverted dropout of `x` at `rate` with the next `x.size` words."""
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"dropout rate must be in [0, 1), got {rate}")
        if rate == 0.0:
            return x
        threshold = np.uint32(min(round(rate * 2**32), 2**32 - 1))
        keep = self.words(x.shape) >= threshold
        return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


def apply_dropout(
    layer: nn.Dropout, x: jax.Array, *, deterministic: bool, stream: DropoutStream | None
) -> jax.Array:
    """`layer(x)` (Flax's own rng) without a stream, else the stream's next mask at its rate."""
    if deterministic or layer.rate == 0.0:
        return x
    if stream is None:
        return layer(x, deterministic=False)
    return stream.drop(x, layer.rate)


__all__ = ["DropoutStream", "apply_dropout", "key_words", "threefry2x32"]
