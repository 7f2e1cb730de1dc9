"""The lifting network of the wavelet trunks, its parameters stacked by level and by layer.

One level, streams all `(B, T, C)` (no downsampling: even and odd are copies):
  analysis   even = odd = splitter(x);  d = odd - P(even);  s = even + U(d)
  converters d' = conv_l(d) per level, s_L' = conv_L(s_L) for the final smooth
  synthesis  (coarse -> fine)  e = s - U_hat(d');  o = d' + P_hat(e);  s_{l-1} = fuser(e, o)

Every level has the same blocks, so their parameters are stacked (L levels, D_l P/U layers
at level l, D = sum of D_l; `<block>` is the tree of one block, e.g. `decoder/ln1/scale`):

  splitter/<block>      leading axis L        (absent for the "identity" kind)
  converter/<block>     leading axis L + 1    (the last one converts the final smooth)
  fuser/<block>         leading axis L
  analysis/{P,U}/{ln/{scale,bias}, conv/{kernel,bias}}    leading axis D, level-major
  synthesis/{P,U}/...   the same (P_hat, U_hat); both absent for fixed lifting

and the network runs as few distinct blocks as XLA has to compile: levels of one dilation and
depth under `lax.scan` (analysis fine -> coarse, synthesis coarse -> fine), each P/U stack's
layers and the L + 1 independent converters under `lax.scan`.
`unroll=True`, and loops of fewer than `MIN_SCAN` steps, run the same computation as Python
loops (a larger program; same function, parameters and dropout masks). Dropout masks come
from one `make_rng("dropout")` per call, drawn site by site as a `DropoutStream` whose group
names the level, block and layer.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from wpjax import lifting as _lifting
from wpjax.checks import check_rank
from wpjax.nn.blocks import (
    MLP,
    ConvBlock,
    CrossAttentionBlock,
    DecoderLayer,
    GPTBlock,
    MLPBlock,
    MultiHeadAttention,
    WaveletAux,
    causal_mask,
    layer_norm,
    lifting_depth,
)
from wpjax.nn.dropout import DropoutStream

KINDS = ("identity", "mlp", "conv", "attention")
FUSERS = ("cross", "mean")
LIFTINGS = ("learned", "haar", "db2")
# fewer levels or layers than this run as Python loops even without `unroll`: XLA compiles
# such short programs faster unrolled (DP-Wavelet's quick preset: 2 levels of 2 layers)
MIN_SCAN = 3


class MemoryCrossFuser(nn.Module):
    """BeT fuser plus memory `(B,T,C) x (B,T,C) x (B,S,C) -> (B,T,C)`.

    e + attn(LN e, LN o, mask); + attn(LN, memory, mem_mask); + MLP(LN); all pre-LN residual.
    """

    n_embd: int
    n_head: int
    pdrop: float
    gelu: str = "erf"
    attn_impl: str = "einsum"

    @nn.compact
    def __call__(
        self,
        even: jax.Array,
        odd: jax.Array,
        memory: jax.Array,
        mask: jax.Array | None,
        mem_mask: jax.Array | None,
        *,
        deterministic: bool = True,
        dropout: DropoutStream | None = None,
    ) -> jax.Array:
        p, impl, det = self.pdrop, self.attn_impl, deterministic
        on = layer_norm("ln_kv")(odd)
        x = even + MultiHeadAttention(self.n_embd, self.n_head, p, p, impl, name="attn")(
            layer_norm("ln1")(even), on, mask, deterministic=det, dropout=dropout
        )
        x = x + MultiHeadAttention(self.n_embd, self.n_head, p, p, impl, name="cross_attn")(
            layer_norm("ln2")(x), memory, mem_mask, deterministic=det, dropout=dropout
        )
        y = MLP(self.n_embd, p, gelu=self.gelu, name="mlp")(
            layer_norm("ln3")(x), deterministic=det, dropout=dropout)
        return x + y


class StreamBlock(nn.Module):
    """A splitter or converter `(B, T, C) -> (B, T, C)` of one `kind` (`KINDS`).

    identity; mlp = residual LN -> Linear; conv = residual LN -> causal conv (k, d=1);
    attention = pre-LN causal GPT block, or with `memory` a DP decoder layer.
    """

    kind: str
    n_embd: int
    n_head: int
    kernel_size: int
    attn_pdrop: float
    resid_pdrop: float
    conv_impl: str = "conv"
    gelu: str = "erf"
    attn_impl: str = "einsum"

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        memory: jax.Array | None = None,
        mask: jax.Array | None = None,
        mem_mask: jax.Array | None = None,
        *,
        deterministic: bool = True,
        dropout: DropoutStream | None = None,
    ) -> jax.Array:
        det = deterministic
        if self.kind == "identity":
            return x
        if self.kind == "mlp":
            return MLPBlock(self.n_embd, self.resid_pdrop, name="mlp")(
                x, deterministic=det, dropout=dropout)
        if self.kind == "conv":
            return ConvBlock(self.n_embd, self.kernel_size, 1, True, skip=True,
                             pdrop=self.resid_pdrop, conv_impl=self.conv_impl,
                             name="conv")(x, deterministic=det, dropout=dropout)
        if memory is not None:
            return DecoderLayer(self.n_embd, self.n_head, self.attn_pdrop, self.gelu,
                                self.attn_impl, name="decoder")(
                x, memory, mask, mem_mask, deterministic=det, dropout=dropout)
        return GPTBlock(self.n_embd, self.n_head, self.attn_pdrop, self.resid_pdrop,
                        gelu=self.gelu, attn_impl=self.attn_impl, name="gpt")(
            x, deterministic=det, dropout=dropout)


def _stacked_init(module: nn.Module, n: int, *args) -> Callable[[jax.Array], dict]:
    """Init of `n` independent copies of `module`'s params, stacked on a new leading axis."""

    def init(key: jax.Array) -> dict:
        keys = jax.random.split(key, n)
        return jax.vmap(lambda k: module.init(k, *args)["params"])(keys)

    return init


def _unstack(tree, sizes: tuple[int, ...] | int) -> list:
    """A stacked tree split along its leading axis into consecutive pieces of `sizes` (an int
    n: n pieces of one, the axis dropped). One `split` per leaf: its gradient is one
    concatenate, where indexing piece by piece would pad and add every piece's gradient."""
    squeeze = isinstance(sizes, int)
    sizes = (1,) * sizes if squeeze else tuple(sizes)
    if tree is None:
        return [None] * len(sizes)
    leaves, treedef = jax.tree.flatten(tree)
    parts = [jax.lax.split(a, sizes) for a in leaves]
    if squeeze:
        parts = [[p[0] for p in ps] for ps in parts]
    return [treedef.unflatten([ps[i] for ps in parts]) for i in range(len(sizes))]


def lifting_stack(
    block: ConvBlock,
    params: dict,
    x: jax.Array,
    *,
    deterministic: bool,
    key: jax.Array | None,
    group: int | jax.Array,
    unroll: bool = False,
) -> jax.Array:
    """Learnable P or U `(B, T, C) -> (B, T, C)`: `block` (LN -> conv -> dropout) per layer.

    `params` is `block`'s tree stacked over the layers (leading axis = depth), run under
    `lax.scan` (a Python loop with `unroll` or fewer than `MIN_SCAN` layers); layer `i`
    draws its dropout mask from `DropoutStream(key, group + i)` (no masks when `key` is
    None). No residual and no nonlinearity, as the official PNet/UNet.
    """
    depth = jax.tree.leaves(params)[0].shape[0]

    def layer(h, p, i):
        stream = None if key is None else DropoutStream(key, group + i)
        return block.apply({"params": p}, h, deterministic=deterministic, dropout=stream)

    if unroll or depth < MIN_SCAN:
        for i, p in enumerate(_unstack(params, depth)):
            x = layer(x, p, i)
        return x
    body = lambda h, inp: (layer(h, *inp), None)
    return jax.lax.scan(body, x, (params, jnp.arange(depth)))[0]


class WaveletCore(nn.Module):
    """Lifting network `(B, T, C) [, memory (B, S, C)] -> ((B, T, C), WaveletAux)`.

    Without memory it is the BeT WaveletNet body; with memory (DP-Wavelet) attention splitters
    and fusers are DP decoder layers that also cross-attend to the memory under `mem_mask`.
    `mask` is the self-attention mask for the memory case (DP's causal mask or None).
    `dilations` has one P/U dilation per level (fine -> coarse); P/U depth per level is
    `lifting_depth`, or ceil((length - 1) / ((k - 1) d)) (`depths()`). `gelu` is the GELU form
    of every feed-forward in it ("erf", the official, or "tanh"); `attn_impl` is every
    attention's `MultiHeadAttention.impl`; `unroll` runs levels and layers as Python loops
    instead of `lax.scan` (see the module docstring for the parameter tree).
    """

    n_embd: int
    n_head: int
    dilations: tuple[int, ...]
    length: int
    kernel_size: int = 3
    lifting_depth: int | None = None
    causal: bool = True
    lifting: str = "learned"
    splitter: str = "attention"
    converter: str = "conv"
    fuser: str = "cross"
    attn_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    conv_impl: str = "conv"
    gelu: str = "erf"
    attn_impl: str = "einsum"
    unroll: bool = False

    def depths(self) -> tuple[int, ...]:
        """P/U layers of each level, fine -> coarse."""
        if self.lifting_depth is not None:
            return (self.lifting_depth,) * len(self.dilations)
        return tuple(lifting_depth(self.length, self.kernel_size, d) for d in self.dilations)

    def _slot(self, level, slot: int):
        """Dropout group of `slot` at `level`: 0 splitter, 1 fuser, 2 converter, then the
        layers of the analysis P, U and synthesis U_hat, P_hat stacks (max depth apart)."""
        return level * (3 + 4 * max(self.depths())) + slot

    def _check_tree(self) -> None:
        if self.is_initializing() or "params" not in self.variables:
            return
        if any(k.endswith("_0") for k in self.variables["params"]):
            raise ValueError(
                "these parameters have the per-level layout of earlier versions "
                "(splitter_0, analysis_0, ...); wpjax.nn.wavelet.convert_params(params) maps "
                "them onto the stacked layout this network uses")

    def _fuser(self, with_memory: bool) -> tuple[nn.Module, Callable]:
        """(fuser module, args(even, odd, memory, mask, mem_mask) -> its call arguments)."""
        c, h, gelu, impl = self.n_embd, self.n_head, self.gelu, self.attn_impl
        p_attn, p_res = self.attn_pdrop, self.resid_pdrop
        mean = lambda e, o: 0.5 * (e + o)
        if not with_memory:
            if self.fuser == "cross":
                return (CrossAttentionBlock(c, h, p_attn, p_res, gelu=gelu, attn_impl=impl),
                        lambda e, o, m, mk, mm: (e, o, mk))
            return (GPTBlock(c, h, p_attn, p_res, gelu=gelu, attn_impl=impl),
                    lambda e, o, m, mk, mm: (mean(e, o),))
        if self.fuser == "cross":
            return (MemoryCrossFuser(c, h, p_attn, gelu, impl),
                    lambda e, o, m, mk, mm: (e, o, m, mk, mm))
        return (DecoderLayer(c, h, p_attn, gelu, impl),
                lambda e, o, m, mk, mm: (mean(e, o), m, mk, mm))

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        memory: jax.Array | None = None,
        mask: jax.Array | None = None,
        mem_mask: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> tuple[jax.Array, WaveletAux]:
        check_rank("x", x, 3, "(batch, time, channels)")
        if x.shape[-1] != self.n_embd:
            raise ValueError(f"x must have n_embd={self.n_embd} channels, got {x.shape}")
        if memory is not None:
            check_rank("memory", memory, 3, "(batch, cond_tokens, channels)")
        self._check_tree()
        n_levels, depths, det, c = len(self.dilations), self.depths(), deterministic, self.n_embd
        if memory is None:
            mask = causal_mask(x.shape[1])  # BeT blocks are always causal
        fixed = None if self.lifting == "learned" else _lifting.fixed_level(self.lifting)
        rates = (self.attn_pdrop, self.resid_pdrop)
        key = None if det or not any(rates) else self.make_rng("dropout")

        def stream(level, slot):
            return None if key is None else DropoutStream(key, self._slot(level, slot))

        # ---- parameters (created from one block each, `n` independent copies)
        stream_kw = dict(n_embd=c, n_head=self.n_head, kernel_size=self.kernel_size,
                         attn_pdrop=self.attn_pdrop, resid_pdrop=self.resid_pdrop,
                         conv_impl=self.conv_impl, gelu=self.gelu, attn_impl=self.attn_impl)
        split_m = StreamBlock(self.splitter, **stream_kw)
        conv_m = StreamBlock(self.converter, **stream_kw)
        fuse_m, fuse_args = self._fuser(memory is not None)
        x0 = jnp.zeros((1,) + x.shape[1:], x.dtype)
        m0 = None if memory is None else jnp.zeros((1,) + memory.shape[1:], memory.dtype)
        p_split = (None if self.splitter == "identity" else self.param(
            "splitter", _stacked_init(split_m, n_levels, x0, m0, mask, mem_mask)))
        p_conv = (None if self.converter == "identity" else self.param(
            "converter", _stacked_init(conv_m, n_levels + 1, x0)))
        p_fuse = self.param("fuser", _stacked_init(
            fuse_m, n_levels, *fuse_args(x0, x0, m0, mask, mem_mask)))
        p_lift = {}
        if fixed is None:
            layer0 = ConvBlock(c, self.kernel_size, 1, self.causal, skip=False)
            init = _stacked_init(layer0, sum(depths), x0)
            for name in ("analysis", "synthesis"):
                p_lift[name] = self.param(name, lambda k, init=init: {
                    "P": init(jax.random.fold_in(k, 0)), "U": init(jax.random.fold_in(k, 1))})

        # ---- one level of each pass, on that level's parameters
        def pu(params, h, level, part, dilation):
            block = ConvBlock(c, self.kernel_size, dilation, self.causal, skip=False,
                              pdrop=self.resid_pdrop, conv_impl=self.conv_impl)
            group = self._slot(level, 3 + part * max(depths))
            return lifting_stack(block, params, h, deterministic=det, key=key, group=group,
                                 unroll=self.unroll)

        def analysis(h, p_s, p_pu, level, dilation):
            even = h if p_s is None else split_m.apply(
                {"params": p_s}, h, memory, mask, mem_mask, deterministic=det,
                dropout=stream(level, 0))
            if fixed is not None:
                return _lifting.fixed_level_analyze(fixed, even, even, dilation=dilation)
            d = even - pu(p_pu["P"], even, level, 0, dilation)
            return even + pu(p_pu["U"], d, level, 1, dilation), d

        def synthesis(s, d, p_pu, p_f, level, dilation):
            if fixed is not None:
                e, o = _lifting.fixed_level_synthesize(fixed, s, d, dilation=dilation)
            else:
                e = s - pu(p_pu["U"], d, level, 2, dilation)
                o = d + pu(p_pu["P"], e, level, 3, dilation)
            return fuse_m.apply({"params": p_f}, *fuse_args(e, o, memory, mask, mem_mask),
                                deterministic=det, dropout=stream(level, 1))

        def convert(p, h, level):
            return h if p is None else conv_m.apply(
                {"params": p}, h, deterministic=det, dropout=stream(level, 2))

        # ---- the passes: scanned over levels where every level has one dilation and depth
        scan = (not self.unroll and n_levels >= MIN_SCAN and len(set(self.dilations)) == 1
                and (fixed is not None or len(set(depths)) == 1))
        levels = jnp.arange(n_levels)
        if scan:
            dil = self.dilations[0]
            by_level = jax.tree.map(lambda a: a.reshape((n_levels, -1) + a.shape[1:]), p_lift)
            smooth, details = jax.lax.scan(
                lambda h, inp: analysis(h, inp[0], inp[1], inp[2], dil), x,
                (p_split, by_level.get("analysis"), levels))
        else:
            lift = {k: _unstack(v, depths) for k, v in p_lift.items()}
            smooth, details = x, []
            for lvl, p_s in enumerate(_unstack(p_split, n_levels)):
                p_pu = lift["analysis"][lvl] if lift else None
                smooth, d = analysis(smooth, p_s, p_pu, lvl, self.dilations[lvl])
                details.append(d)
            details = jnp.stack(details)

        streams = jnp.concatenate([details, smooth[None]])  # (L + 1, B, T, C)
        if p_conv is None:
            converted = streams
        elif self.unroll or n_levels + 1 < MIN_SCAN:
            converted = jnp.stack([convert(p, streams[i], i) for i, p in
                                   enumerate(_unstack(p_conv, n_levels + 1))])
        else:  # independent blocks: scanned, each step one plain (unbatched) block
            converted = jax.lax.scan(lambda _, inp: (None, convert(*inp)), None,
                                     (p_conv, streams, jnp.arange(n_levels + 1)))[1]
        details, smooth = converted[:n_levels], converted[n_levels]

        if scan:
            out, fused = jax.lax.scan(
                lambda s, inp: (lambda y: (y, y))(synthesis(s, *inp, dil)), smooth,
                (details, by_level.get("synthesis"), p_fuse, levels), reverse=True)
        else:
            out, fused = smooth, [None] * n_levels
            p_f = _unstack(p_fuse, n_levels)
            for lvl in reversed(range(n_levels)):
                p_pu = lift["synthesis"][lvl] if lift else None
                out = synthesis(out, details[lvl], p_pu, p_f[lvl], lvl, self.dilations[lvl])
                fused[lvl] = out
        approx = (smooth, *(fused[lvl] for lvl in reversed(range(n_levels))))
        return out, WaveletAux(details=tuple(details[i] for i in range(n_levels)),
                               approx=tuple(approx))


__all__ = ["FUSERS", "KINDS", "LIFTINGS", "MIN_SCAN", "MemoryCrossFuser", "StreamBlock",
           "WaveletCore", "lifting_stack"]
