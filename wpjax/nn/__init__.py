"""Flax linen trunks: `MinGPT`, `WaveletNet` (BeT), `TransformerForDiffusion`, `DPWavelet` (DP).

Every trunk returns `(out, aux)`; `aux` is a `WaveletAux` (empty tuples for the non-wavelet
trunks) consumed by `wpjax.losses.wavelet_losses`.
"""

from wpjax.nn.blocks import EMPTY_AUX, WaveletAux
from wpjax.nn.mingpt import MinGPT, MinGPTConfig
from wpjax.nn.tdiff import TDiffConfig, TransformerForDiffusion
from wpjax.nn.wavelet import DPWavelet, DPWaveletConfig, WaveletConfig, WaveletNet

__all__ = [
    "EMPTY_AUX",
    "DPWavelet",
    "DPWaveletConfig",
    "MinGPT",
    "MinGPTConfig",
    "TDiffConfig",
    "TransformerForDiffusion",
    "WaveletAux",
    "WaveletConfig",
    "WaveletNet",
]
