"""How a diffusion policy samples its actions: `SamplingOptions`, one frozen dataclass.

`wpjax.algos.diffusion.DiffusionConfig.sampling` holds one; every experiment and benchmark
CLI sets its fields under the same names (`--sampler ddim-10` sets `sampler` and
`denoising_steps`; `--dtype`, `--gelu`, `--truncate` / `--no-truncate`, `--condition-cache` /
`--no-condition-cache`, `--attn-impl`, `--ddim-eta` the field of that name; docs/cli.md).
The module imports neither JAX nor any other project module, so that a CLI checks the
options while it parses its flags (the original env's worker processes import such a CLI).

Which options pay where is measured in BENCHMARKS.md, "Sampling options".
"""

from __future__ import annotations

import dataclasses

__all__ = [
    "ATTN_IMPLS",
    "DTYPES",
    "GELUS",
    "SAMPLERS",
    "SamplingOptions",
    "parse_sampler",
]

SAMPLERS = ("ddpm", "ddim")
DTYPES = ("float32", "bfloat16")
GELUS = ("erf", "tanh")  # wpjax.nn.blocks.GELUS (tests/test_algos.py checks they agree)
ATTN_IMPLS = ("einsum", "reduce")  # wpjax.nn.blocks.ATTN_IMPLS (checked there too)


@dataclasses.dataclass(frozen=True)
class SamplingOptions:
    """The sampler of `act` and the form of the network it calls (frozen; checked on creation).

    Fields:
      sampler:         "ddpm" (fixed_small variance) or "ddim", as diffusers' schedulers.
      denoising_steps: network calls per `act` (>= 1; at most the config's
                       `num_train_timesteps`, which `DiffusionConfig` checks).
      ddim_eta:        DDIM's noise scale (>= 0; 0 is deterministic DDIM); "ddim" only.
      dtype:           compute dtype of the network's calls at sampling time: "float32" or
                       "bfloat16" (parameters cast once per `act`, activations in that dtype,
                       LayerNorm statistics float32; the sampler's own update stays float32).
                       Changes the numerics.
      gelu:            GELU form of the trunk at sampling time: None keeps the trained one;
                       "tanh" is the approximation XLA fuses into the matmul before it on a
                       GPU (trunks with a `gelu` field: DP-T, DP-Wavelet). Same parameters;
                       changes the numerics.
      truncate:        run the network on the first n_obs_steps - 1 + n_action_steps tokens
                       only, the ones the executed actions depend on (same actions up to float
                       rounding). None: wherever that is exact (a causal DP-T or DP-Wavelet,
                       `diffusion.truncation_is_exact`); True: required (else a ValueError);
                       False: all `horizon` tokens, as DP.
      condition_cache: encode the observations' part of DP-T's condition memory (its tokens
                       and every layer's cross-attention keys and values of them) once per
                       `act` instead of at every denoising step (same actions up to float
                       rounding). None: on for a DP-T trunk; True: required; False: the network
                       as trained, every step.
      attn_impl:       form of the trunk's attentions at sampling time: None keeps the trunk's
                       own; "einsum" (batched matmuls over batch and heads) or "reduce"
                       (broadcast products summed in float32, no transposes; pays at small
                       batches only). Same function and parameters.
    """

    sampler: str = "ddpm"
    denoising_steps: int = 100
    ddim_eta: float = 0.0
    dtype: str = "float32"
    gelu: str | None = None
    truncate: bool | None = None
    condition_cache: bool | None = None
    attn_impl: str | None = None

    def __post_init__(self) -> None:
        _check_choice("sampler", self.sampler, SAMPLERS)
        # a wrong type is a TypeError (also for a traced value, which a sweep then runs as a
        # separate program), a wrong value a ValueError
        steps = self.denoising_steps
        if isinstance(steps, bool) or not isinstance(steps, int):
            raise TypeError(f"denoising_steps must be an int, got {type(steps).__name__}")
        if steps < 1:
            raise ValueError(f"denoising_steps must be >= 1, got {steps}")
        eta = self.ddim_eta
        if isinstance(eta, bool) or not isinstance(eta, int | float):
            raise TypeError(f"ddim_eta must be a number, got {type(eta).__name__}")
        if not eta >= 0:
            raise ValueError(f"ddim_eta must be >= 0, got {eta}")
        if eta and self.sampler != "ddim":
            raise ValueError(f"ddim_eta={eta} applies to sampler='ddim' only, got sampler="
                             f"{self.sampler!r}; use ddim or leave ddim_eta at 0")
        _check_choice("dtype", self.dtype, DTYPES)
        _check_choice("gelu", self.gelu, GELUS, optional=True)
        _check_choice("attn_impl", self.attn_impl, ATTN_IMPLS, optional=True)
        for name in ("truncate", "condition_cache"):
            if getattr(self, name) not in (None, True, False):
                raise ValueError(f"{name} must be None, True or False, got "
                                 f"{getattr(self, name)!r}")

    def replace(self, **changes: object) -> SamplingOptions:
        """A copy with `changes` (field names; a misspelt one is a TypeError naming it)."""
        return dataclasses.replace(self, **changes)

    def words(self) -> list[str]:
        """The options that differ from the defaults, other than the sampler and its steps,
        as words ('bfloat16', 'tanh-gelu', 'all-tokens', ...); empty for the defaults."""
        return [w for w in (
            self.ddim_eta and f"eta-{self.ddim_eta:g}",
            self.dtype != "float32" and self.dtype,
            self.gelu and f"{self.gelu}-gelu",
            {True: "truncated", False: "all-tokens"}.get(self.truncate),
            {True: "condition-cached", False: "condition-every-step"}.get(self.condition_cache),
            self.attn_impl and f"{self.attn_impl}-attention",
        ) if w]

    def label(self) -> str:
        """'ddim-10', or with other options 'ddim-10 bfloat16 tanh-gelu': the sampler, its
        steps and `words()` (a key that tells two evaluations' sampling apart)."""
        return " ".join([f"{self.sampler}-{self.denoising_steps}", *self.words()])


def parse_sampler(text: str) -> tuple[str, int]:
    """'ddim-10' -> ('ddim', 10): a sampler and its denoising steps in one word (the CLIs'
    `--sampler` / `--samplers`); a ValueError that shows the form otherwise."""
    name, _, steps = text.partition("-")
    if name not in SAMPLERS or not steps.isdigit() or int(steps) < 1:
        raise ValueError(f"a sampler looks like ddim-10 or ddpm-100 (one of {SAMPLERS}, a "
                         f"dash, denoising steps >= 1), got {text!r}")
    return name, int(steps)


def _check_choice(name: str, value: object, choices: tuple[str, ...], *,
                  optional: bool = False) -> None:
    if value is None and optional:
        return
    if value not in choices:
        allowed = ("None or " if optional else "") + f"one of {choices}"
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
