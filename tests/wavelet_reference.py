"""Frozen reference: the wavelet trunks' forward as first written (one Flax module per level,
block and layer; parameter tree `core/{splitter,converter,fuser}_l`, `core/{analysis,
synthesis}_l/{P,U}/layer_i`), used only to test that `wpjax.nn.wavelet` computes the same
function and that `convert_params` maps this tree onto today's. It shares the blocks
(attention, decoder layers, conv blocks) with the library, whose own tests check them.
"""

from __future__ import annotations

import flax.linen as nn

from wpjax import lifting as _lifting
from wpjax.nn.blocks import (
    INIT_STD,
    MLP,
    ConvBlock,
    CrossAttentionBlock,
    DecoderLayer,
    GPTBlock,
    MLPBlock,
    MultiHeadAttention,
    WaveletAux,
    causal_mask,
    dense,
    layer_norm,
    lifting_depth,
)
from wpjax.nn.tdiff import ActionStem, ConditionEncoder, dp_masks


class MemoryCrossFuser(nn.Module):
    n_embd: int
    n_head: int
    pdrop: float
    gelu: str = "erf"
    attn_impl: str = "einsum"

    @nn.compact
    def __call__(self, even, odd, memory, mask, mem_mask, *, deterministic=True):
        p, impl = self.pdrop, self.attn_impl
        on = layer_norm("ln_kv")(odd)
        x = even + MultiHeadAttention(self.n_embd, self.n_head, p, p, impl, name="attn")(
            layer_norm("ln1")(even), on, mask, deterministic=deterministic)
        x = x + MultiHeadAttention(self.n_embd, self.n_head, p, p, impl, name="cross_attn")(
            layer_norm("ln2")(x), memory, mem_mask, deterministic=deterministic)
        y = MLP(self.n_embd, p, gelu=self.gelu, name="mlp")(
            layer_norm("ln3")(x), deterministic=deterministic)
        return x + y


class Stream(nn.Module):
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
    def __call__(self, x, memory=None, mask=None, mem_mask=None, *, deterministic=True):
        if self.kind == "identity":
            return x
        if self.kind == "mlp":
            return MLPBlock(self.n_embd, self.resid_pdrop, name="mlp")(
                x, deterministic=deterministic)
        if self.kind == "conv":
            return ConvBlock(self.n_embd, self.kernel_size, 1, True, skip=True,
                             pdrop=self.resid_pdrop, conv_impl=self.conv_impl,
                             name="conv")(x, deterministic=deterministic)
        if memory is not None:
            return DecoderLayer(self.n_embd, self.n_head, self.attn_pdrop, self.gelu,
                                self.attn_impl, name="decoder")(x, memory, mask, mem_mask,
                                                                deterministic=deterministic)
        return GPTBlock(self.n_embd, self.n_head, self.attn_pdrop, self.resid_pdrop,
                        gelu=self.gelu, attn_impl=self.attn_impl, name="gpt")(
            x, deterministic=deterministic)


class LiftingStack(nn.Module):
    n_embd: int
    depth: int
    kernel_size: int = 3
    dilation: int = 2
    causal: bool = True
    pdrop: float = 0.1
    conv_impl: str = "conv"

    @nn.compact
    def __call__(self, x, *, deterministic=True):
        for i in range(self.depth):
            x = ConvBlock(self.n_embd, self.kernel_size, self.dilation, self.causal,
                          skip=False, pdrop=self.pdrop, conv_impl=self.conv_impl,
                          name=f"layer_{i}")(x, deterministic=deterministic)
        return x


class PU(nn.Module):
    n_embd: int
    depth: int
    kernel_size: int
    dilation: int
    causal: bool
    pdrop: float
    conv_impl: str = "conv"

    def setup(self):
        args = (self.n_embd, self.depth, self.kernel_size, self.dilation, self.causal, self.pdrop,
                self.conv_impl)
        self.P = LiftingStack(*args)
        self.U = LiftingStack(*args)

    def analyze(self, even, odd, *, deterministic):
        d = odd - self.P(even, deterministic=deterministic)
        return even + self.U(d, deterministic=deterministic), d

    def synthesize(self, s, d, *, deterministic):
        even = s - self.U(d, deterministic=deterministic)
        return even, d + self.P(even, deterministic=deterministic)

    def __call__(self, even, odd, *, deterministic=True):
        return self.analyze(even, odd, deterministic=deterministic)


class WaveletCore(nn.Module):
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

    def _depth(self, dil):
        if self.lifting_depth is not None:
            return self.lifting_depth
        return lifting_depth(self.length, self.kernel_size, dil)

    @nn.compact
    def __call__(self, x, memory=None, mask=None, mem_mask=None, *, deterministic=True):
        n_levels = len(self.dilations)
        det = deterministic
        stream = dict(n_embd=self.n_embd, n_head=self.n_head, kernel_size=self.kernel_size,
                      attn_pdrop=self.attn_pdrop, resid_pdrop=self.resid_pdrop,
                      conv_impl=self.conv_impl, gelu=self.gelu, attn_impl=self.attn_impl)
        if memory is None:
            mask = causal_mask(x.shape[1])
        fixed = None if self.lifting == "learned" else _lifting.fixed_level(self.lifting)

        def pu(prefix, lvl):
            return PU(self.n_embd, self._depth(self.dilations[lvl]), self.kernel_size,
                      self.dilations[lvl], self.causal, self.resid_pdrop, self.conv_impl,
                      name=f"{prefix}_{lvl}")

        smooth, details = x, []
        for lvl in range(n_levels):
            even = Stream(self.splitter, **stream, name=f"splitter_{lvl}")(
                smooth, memory, mask, mem_mask, deterministic=det)
            if fixed is None:
                smooth, d = pu("analysis", lvl).analyze(even, even, deterministic=det)
            else:
                smooth, d = _lifting.fixed_level_analyze(
                    fixed, even, even, dilation=self.dilations[lvl])
            details.append(d)
        details = [Stream(self.converter, **stream, name=f"converter_{lvl}")(d, deterministic=det)
                   for lvl, d in enumerate(details)]
        smooth = Stream(self.converter, **stream, name=f"converter_{n_levels}")(
            smooth, deterministic=det)
        approx = [smooth]
        for lvl in reversed(range(n_levels)):
            d = details[lvl]
            if fixed is None:
                even, odd = pu("synthesis", lvl).synthesize(smooth, d, deterministic=det)
            else:
                even, odd = _lifting.fixed_level_synthesize(
                    fixed, smooth, d, dilation=self.dilations[lvl])
            smooth = self._fuse(lvl, even, odd, memory, mask, mem_mask, det)
            approx.append(smooth)
        return smooth, WaveletAux(details=tuple(details), approx=tuple(approx))

    def _fuse(self, lvl, even, odd, memory, mask, mem_mask, det):
        name, gelu, impl = f"fuser_{lvl}", self.gelu, self.attn_impl
        p_attn, p_res = self.attn_pdrop, self.resid_pdrop
        if memory is None:
            if self.fuser == "cross":
                return CrossAttentionBlock(self.n_embd, self.n_head, p_attn, p_res, gelu=gelu,
                                           attn_impl=impl, name=name)(
                    even, odd, mask, deterministic=det)
            return GPTBlock(self.n_embd, self.n_head, p_attn, p_res, gelu=gelu, attn_impl=impl,
                            name=name)(0.5 * (even + odd), deterministic=det)
        if self.fuser == "cross":
            return MemoryCrossFuser(self.n_embd, self.n_head, p_attn, gelu, impl, name=name)(
                even, odd, memory, mask, mem_mask, deterministic=det)
        return DecoderLayer(self.n_embd, self.n_head, p_attn, gelu, impl, name=name)(
            0.5 * (even + odd), memory, mask, mem_mask, deterministic=det)


class WaveletNet(nn.Module):
    """The first WaveletNet; `config` is today's `WaveletConfig`."""

    config: object

    @nn.compact
    def __call__(self, x, *, deterministic=True):
        cfg = self.config
        t = x.shape[1]
        pos = self.param("pos_emb", nn.initializers.normal(INIT_STD), (cfg.block_size, cfg.n_embd))
        h = dense(cfg.n_embd, name="tok_emb")(x) + pos[:t]
        h = nn.Dropout(cfg.embd_pdrop)(h, deterministic=deterministic)
        h, aux = WaveletCore(
            cfg.n_embd, cfg.n_head, cfg.dilations(), cfg.block_size, cfg.kernel_size,
            cfg.lifting_depth, cfg.causal, cfg.lifting, cfg.splitter, cfg.converter, cfg.fuser,
            cfg.attn_pdrop, cfg.resid_pdrop, cfg.conv_impl, attn_impl=cfg.attn_impl,
            name="core")(h, deterministic=deterministic)
        return dense(cfg.out_dim, use_bias=False, name="head")(layer_norm("ln_f")(h)), aux


class DPWavelet(nn.Module):
    """The first DP-Wavelet; `config` is today's `DPWaveletConfig`."""

    config: object

    @nn.compact
    def __call__(self, sample, timestep, cond, *, deterministic=True):
        cfg = self.config
        memory = ConditionEncoder(cfg.n_emb, cfg.n_obs_steps, cfg.p_drop_emb, name="cond")(
            timestep, cond, deterministic=deterministic)
        x = ActionStem(cfg.n_emb, cfg.horizon, cfg.p_drop_emb, name="stem")(
            sample, deterministic=deterministic)
        mask, mem_mask = dp_masks(x.shape[1], memory.shape[1], cfg.causal_attn)
        h, aux = WaveletCore(
            cfg.n_emb, cfg.n_head, cfg.dilations(), cfg.horizon, cfg.kernel_size,
            cfg.lifting_depth, cfg.causal, cfg.lifting, cfg.splitter, cfg.converter, cfg.fuser,
            cfg.p_drop_attn, cfg.p_drop_attn, cfg.conv_impl, cfg.gelu, cfg.attn_impl,
            name="core")(x, memory, mask, mem_mask, deterministic=deterministic)
        return dense(cfg.action_dim, name="head")(layer_norm("ln_f")(h)), aux


def reference_for(model: nn.Module) -> nn.Module:
    """The frozen reference trunk of the same kind and config as `model`."""
    kind = {"WaveletNet": WaveletNet, "DPWavelet": DPWavelet}[type(model).__name__]
    return kind(config=model.config)
