"""Train-step throughput (samples/s) of the official PyTorch code, optionally next to wpjax.

    python -m experiments.bench.official                 # eager + torch.compile, paper configs
    python -m experiments.bench.official --also-wpjax    # + bench.train's cases, same process
    python -m experiments.bench.official --preset quick --device cpu --impls eager   # CPU check

The networks are the official classes, imported at run time from the git-ignored folder
`.official/` (never copied into this repository; docs/performance.md says how to fill it):
  * BeT kitchen: the official WaveletNet latent generator (kitchen_carla, 4 levels, 120 embd,
    6 heads, window 10, splitter "attn", converter "conv") and BeT's MinGPT latent generator
    (the official repo's d3il copy, 6 layers / 6 heads / 120 embd), with the official k-means
    discretizer (64 bins) encoding each batch, focal loss + 1000 x offset MSE + 0.1 L_detail
    + 0.1 L_approx (the official wavelet losses), grad-norm clip 1.0 and the models' own AdamW
    groups (lr 1e-4, wd 0.1, betas 0.9/0.95); batch 64 and 1024, obs 30, action 9.
  * DP Push-T: Diffusion Policy's TransformerForDiffusion (real-stanford/diffusion_policy;
    8 layers, 4 heads, 256 embd) and the official WaveletNetForDiffusion (8 layers -> 5
    levels, splitter "attn", converter "conv"), horizon 16, 2 obs steps, obs 20, action 2,
    batch 256. "DP-Wavelet" is the code as shipped (its wavelet blocks get n_emb where n_head
    is expected: 256 heads of size 1); "DP-Wavelet-4h" patches only that argument to 4 heads,
    which is what wpjax implements. The step is DP's compute_loss (mask generator, DDPM
    add_noise with 100 squaredcos_cap_v2 steps, epsilon MSE + 0.1 L_detail + 0.1 L_approx),
    backward, AdamW (the models' groups), cosine LR schedule and the official EMAModel step.
One "step" is therefore a full optimiser step. Batches are synthetic and already on the
device (data loading is excluded, as in bench.train). Each step is timed with a device
synchronisation after it (the official loops read the loss every step); the median over
`--timed-steps` steps after `--warmup` steps is kept. "compile_s" is the wall time of the first step
(torch.compile's compilation happens there). torch.compile failures are caught and reported.
TF32 is off, as in PyTorch's defaults and the official code's torch 1.13; `--tf32` turns it
on (JAX uses TF32 for float32 matmuls on H100 by default).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import importlib
import importlib.machinery
import importlib.util
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from experiments import cli
from experiments.bench.harness import device_label, selected_train_cases, time_train_case, timed
from experiments.rundir import REPO

OFFICIAL = REPO / ".official"
WAVELET_REPO = "hhuang-code/Wavelet_Policy"
DP_REPO = "real-stanford/diffusion_policy"

TORCH_HINT = (
    "PyTorch is not importable. Install it in this environment (it is not a wpjax dependency), "
    "e.g. `pip install torch` (CPU wheel), or use an image that has it. Only `--wpjax-only` "
    "runs without torch."
)
OFFICIAL_HINT = (
    "The official code is not in {root}. Fill it (it is git-ignored, never committed):\n"
    "  git clone https://github.com/hhuang-code/Wavelet_Policy {root}/Wavelet_Policy\n"
    "  git clone https://github.com/real-stanford/diffusion_policy {root}/diffusion_policy\n"
    "(or, without the large assets, `git archive HEAD kitchen_carla pusht_transport d3il/agents` "
    "from a bare copy); see docs/performance.md."
)

try:  # the torch side is optional: the module imports (and --help works) without it
    import torch
    import torch.nn.functional as F
except ImportError:  # pragma: no cover - exercised where torch is absent
    torch = None  # type: ignore[assignment]
    F = None  # type: ignore[assignment]

BET_NAMES = ("MinGPT", "WaveletNet")
DP_NAMES = ("DP-T", "DP-Wavelet", "DP-Wavelet-4h")
ALL_NAMES = BET_NAMES + DP_NAMES
BASELINE = {"WaveletNet": "MinGPT", "DP-Wavelet": "DP-T", "DP-Wavelet-4h": "DP-T"}
WPJAX_NAME = {"DP-Wavelet-4h": "DP-Wavelet"}  # torch name -> the wpjax trunk it is compared with


def require_torch() -> None:
    """Exit with an install hint when torch is missing."""
    if torch is None:
        raise SystemExit(TORCH_HINT)


# ----------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class BeTCase:
    """Sizes of a BeT latent generator (MinGPT: n_layer layers; WaveletNet: n_layer levels)."""

    n_layer: int = 6
    n_head: int = 6
    n_embd: int = 120
    window: int = 10
    n_bins: int = 64
    obs_dim: int = 30
    action_dim: int = 9
    dropout: float = 0.1
    offset_scale: float = 1000.0
    focal_gamma: float = 2.0
    wavelet_weight: float = 0.1


@dataclasses.dataclass(frozen=True)
class DPCase:
    """Sizes of a Diffusion Policy transformer / wavelet trunk (low-dim, obs as condition)."""

    horizon: int = 16
    n_obs_steps: int = 2
    n_layer: int = 8
    n_head: int = 4
    n_emb: int = 256
    obs_dim: int = 20
    action_dim: int = 2
    p_drop_emb: float = 0.0
    p_drop_attn: float = 0.01
    num_train_timesteps: int = 100
    wavelet_weight: float = 0.1
    warmup_steps: int = 1000
    total_steps: int = 100_000


def torch_cases(preset: str) -> list[tuple[str, str, BeTCase | DPCase]]:
    """(group, name, sizes) of each torch trunk; the same configs as bench.train's at
    `preset` ("paper" or "quick")."""
    if preset not in ("paper", "quick"):
        raise ValueError(f"preset must be 'paper' or 'quick', got {preset!r}")
    if preset == "quick":
        mingpt = BeTCase(n_layer=2, n_head=2, n_embd=16, window=8, n_bins=8)
        wavelet = BeTCase(n_layer=2, n_head=2, n_embd=16, window=8, n_bins=8)
        dp = DPCase(horizon=8, n_layer=2, n_head=2, n_emb=16)
    else:
        mingpt, wavelet, dp = BeTCase(), BeTCase(n_layer=4), DPCase()
    return [("BeT kitchen", "MinGPT", mingpt), ("BeT kitchen", "WaveletNet", wavelet),
            ("DP Push-T", "DP-T", dp), ("DP Push-T", "DP-Wavelet", dp),
            ("DP Push-T", "DP-Wavelet-4h", dp)]


# ----------------------------------------------------------------------------- official code


def _stub(name: str, why: str) -> types.ModuleType:
    """An empty module standing in for an import the timed code never uses."""
    mod = types.ModuleType(name)
    mod.__spec__ = importlib.machinery.ModuleSpec(name, None)
    mod.__doc__ = f"wpjax stand-in: {why}"
    mod.__wpjax_standin__ = True  # type: ignore[attr-defined]
    sys.modules[name] = mod
    return mod


class _DDPMStandIn:
    """Stand-in for diffusers' DDPMScheduler where diffusers is absent: what the train step uses.

    `config.num_train_timesteps`, `config.prediction_type` and `add_noise` with the
    squaredcos_cap_v2 schedule (betas clipped at 0.999), moving `alphas_cumprod` to the
    sample's device on every call as diffusers 0.11 does.
    """

    def __init__(self, num_train_timesteps: int = 100, prediction_type: str = "epsilon") -> None:
        f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
        n = num_train_timesteps
        betas = torch.tensor([min(1 - f((i + 1) / n) / f(i / n), 0.999) for i in range(n)],
                             dtype=torch.float32)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)
        self.config = types.SimpleNamespace(num_train_timesteps=n, prediction_type=prediction_type)

    def add_noise(self, x: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """sqrt(abar_t) x + sqrt(1 - abar_t) noise, abar broadcast over the trailing dims."""
        ac = self.alphas_cumprod.to(device=x.device, dtype=x.dtype)
        t = t.to(x.device)
        a = ac[t].sqrt().reshape(-1, *([1] * (x.dim() - 1)))
        s = (1 - ac[t]).sqrt().reshape(-1, *([1] * (x.dim() - 1)))
        return a * x + s * noise


@dataclasses.dataclass
class Official:
    """Handles on the official classes and a record of what had to be stood in for."""

    WaveletNet: Any
    MinGPT: Any
    KMeansDiscretizer: Any
    waveletnet_for_diffusion: Any
    TransformerForDiffusion: Any
    EMAModel: Any
    LowdimMaskGenerator: Any
    make_noise_scheduler: Callable[[int], Any]
    standins: list[str]
    sources: dict[str, str]
    commits: dict[str, str]


def _commit(path: Path) -> str:
    f = path / "COMMIT"
    if f.is_file():
        return f.read_text().strip()
    try:
        return subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def load_official(root: Path = OFFICIAL) -> Official:
    """Import the official modules from `root` (sys.path), standing in only for unused imports.

    Layout: root/Wavelet_Policy/{kitchen_carla,d3il,pusht_transport} and
    root/diffusion_policy (for TransformerForDiffusion, absent from the Wavelet repo).
    """
    require_torch()
    wp, dp = root / "Wavelet_Policy", root / "diffusion_policy"
    paths = [wp / "kitchen_carla", wp / "d3il", wp / "pusht_transport", dp]
    need = [wp / "kitchen_carla/models/libraries/waveletnet/model.py",
            wp / "d3il/agents/models/wavelet/latent_generators/mingpt.py",
            wp / "pusht_transport/diffusion_policy/model/diffusion/waveletnet_for_diffusion.py",
            dp / "diffusion_policy/model/diffusion/transformer_for_diffusion.py"]
    missing = [str(p) for p in need if not p.is_file()]
    if missing:
        raise FileNotFoundError(
            OFFICIAL_HINT.format(root=root) + "\nmissing: " + ", ".join(missing))
    if importlib.util.find_spec("einops") is None:
        raise ImportError("the official code needs einops: pip install einops")
    for name in ("models", "utils", "agents", "diffusion_policy"):
        mod = sys.modules.get(name)
        file = str(getattr(mod, "__file__", None) or list(getattr(mod, "__path__", [""]))[:1])
        if mod is not None and str(root) not in file:
            raise ImportError(f"a module {name!r} from {file} is already imported; the official "
                              "code needs that top-level name (run in a fresh process)")
    standins = []
    # imported at the top of official files but unused by anything timed here
    for name, why in (("wandb", "logging only (kitchen_carla/utils, d3il utils)"),
                      ("pandas", "imported, unused, by waveletnet/model.py")):
        if importlib.util.find_spec(name) is None:
            _stub(name, why)
            standins.append(f"{name}: empty module ({why})")
    for p in reversed(paths):
        if str(p) not in sys.path:
            sys.path.insert(0, str(p))
    k_wavelet = importlib.import_module("models.latent_generators.waveletnet")
    k_means = importlib.import_module("models.action_ae.discretizers.k_means")
    # d3il's MinGPT latent generator imports `agents.models.bet.*`, which the repo ships as
    # `agents.models.wavelet.*` (same files): alias the package, copy nothing.
    d3il_pkg = importlib.import_module("agents.models.wavelet")
    sys.modules.setdefault("agents.models.bet", d3il_pkg)
    sys.modules["agents.models"].bet = d3il_pkg  # type: ignore[attr-defined]
    d_mingpt = importlib.import_module("agents.models.wavelet.latent_generators.mingpt")
    wfd = importlib.import_module("diffusion_policy.model.diffusion.waveletnet_for_diffusion")
    tfd = importlib.import_module("diffusion_policy.model.diffusion.transformer_for_diffusion")
    ema = importlib.import_module("diffusion_policy.model.diffusion.ema_model")
    mask = importlib.import_module("diffusion_policy.model.diffusion.mask_generator")
    try:
        from diffusers.schedulers.scheduling_ddpm import DDPMScheduler

        def make_noise_scheduler(n: int) -> Any:
            return DDPMScheduler(num_train_timesteps=n, beta_start=0.0001, beta_end=0.02,
                                 beta_schedule="squaredcos_cap_v2", variance_type="fixed_small",
                                 clip_sample=True, prediction_type="epsilon")
    except ImportError:
        make_noise_scheduler = _DDPMStandIn
        standins.append("diffusers.DDPMScheduler: add_noise stand-in (diffusers not installed)")
    mods = {"WaveletNet (BeT)": k_wavelet, "KMeansDiscretizer": k_means, "MinGPT (BeT)": d_mingpt,
            "WaveletNetForDiffusion": wfd, "TransformerForDiffusion": tfd, "EMAModel": ema,
            "LowdimMaskGenerator": mask}
    return Official(
        WaveletNet=k_wavelet.WaveletNet, MinGPT=d_mingpt.MinGPT,
        KMeansDiscretizer=k_means.KMeansDiscretizer, waveletnet_for_diffusion=wfd,
        TransformerForDiffusion=tfd.TransformerForDiffusion, EMAModel=ema.EMAModel,
        LowdimMaskGenerator=mask.LowdimMaskGenerator, make_noise_scheduler=make_noise_scheduler,
        standins=standins,
        sources={k: str(Path(m.__file__).relative_to(root)) for k, m in mods.items()},
        commits={WAVELET_REPO: _commit(wp), DP_REPO: _commit(dp)},
    )


@contextlib.contextmanager
def wavelet_heads(wfd: Any, n_head: int) -> Iterator[None]:
    """While active, the official DP WaveletBlock gets `n_head` heads instead of n_emb."""
    orig = wfd.WaveletBlock

    class WaveletBlockFixedHeads(orig):  # type: ignore[misc, valid-type]
        def __init__(self, n_emb: int, _n_head: int, *args: Any, **kwargs: Any) -> None:
            super().__init__(n_emb, n_head, *args, **kwargs)

    wfd.WaveletBlock = WaveletBlockFixedHeads
    try:
        yield
    finally:
        wfd.WaveletBlock = orig


# ----------------------------------------------------------------------------- train steps


@dataclasses.dataclass
class StepSetup:
    """One trunk ready to train: `step(i)` runs optimiser step i and returns the loss tensor."""

    step: Callable[[int], Any]
    params: int
    notes: str = ""


def _n_params(module: Any) -> int:
    return sum(p.numel() for p in module.parameters())


def build_bet(off: Official, name: str, cfg: BeTCase, batch: int, device: str, *,
              compile_mode: str | None, pool: int = 4, seed: int = 0) -> StepSetup:
    """Official BeT latent generator + k-means discretizer: the kitchen prior's train step."""
    torch.manual_seed(seed)
    common = dict(input_dim=cfg.obs_dim, n_layer=cfg.n_layer, n_head=cfg.n_head,
                  n_embd=cfg.n_embd, embd_pdrop=cfg.dropout, resid_pdrop=cfg.dropout,
                  attn_pdrop=cfg.dropout, block_size=cfg.window, vocab_size=cfg.n_bins,
                  action_dim=cfg.action_dim, predict_offsets=True,
                  offset_loss_scale=cfg.offset_scale, focal_loss_gamma=cfg.focal_gamma)
    if name == "WaveletNet":  # the official kitchen run: scaler=attn, converter=conv
        lg = off.WaveletNet(**common, detail_loss_weight=cfg.wavelet_weight,
                            smooth_loss_weight=cfg.wavelet_weight, converter="conv",
                            scaler="attn", kernel_height=1, kernel_width=3)
    elif name == "MinGPT":
        lg = off.MinGPT(**common)
    else:
        raise ValueError(f"unknown BeT trunk {name!r}")
    lg = lg.to(device)
    lg.train()
    opt = lg.get_optimizer(weight_decay=0.1, learning_rate=1e-4, betas=(0.9, 0.95))
    params = _n_params(lg.model)
    if compile_mode is not None:  # after the optimiser: parameter names keep their prefix
        lg.model = torch.compile(lg.model, mode=None if compile_mode == "default" else compile_mode)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    disc = off.KMeansDiscretizer(action_dim=cfg.action_dim, num_bins=cfg.n_bins, device=device,
                                 predict_offsets=True)
    all_actions = torch.rand(2400, cfg.action_dim, generator=gen) * 2 - 1  # as synthetic_dataset's
    with open(os.devnull, "w") as null, contextlib.redirect_stderr(null):  # k-means' tqdm bar
        disc.fit_discretizer(all_actions.to(device))
    obs = torch.randn(pool, batch, cfg.window, cfg.obs_dim, generator=gen).to(device)
    act = (torch.rand(pool, batch, cfg.window, cfg.action_dim, generator=gen) * 2 - 1).to(device)

    def step(i: int) -> Any:
        o, a = obs[i % pool], act[i % pool]
        opt.zero_grad(set_to_none=True)
        latent = disc.encode_into_latent(a, o)   # (bins (B,T,1), offsets (B,T,A))
        _, loss = lg.get_latent_and_loss(obs_rep=o, target_latents=latent)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(lg.parameters(), 1.0)
        opt.step()
        return loss

    return StepSetup(step=step, params=params)


def _cosine_with_warmup(warmup: int, total: int) -> Callable[[int], float]:
    """LR factor of diffusers' get_cosine_schedule_with_warmup (half a cosine)."""
    def f(s: int) -> float:
        if s < warmup:
            return s / max(1, warmup)
        p = (s - warmup) / max(1, total - warmup)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * p)))
    return f


def build_dp(off: Official, name: str, cfg: DPCase, batch: int, device: str, *,
             compile_mode: str | None, pool: int = 4, seed: int = 0) -> StepSetup:
    """DP-T or the official DP-Wavelet with DP's low-dim compute_loss, AdamW, cosine LR, EMA."""
    torch.manual_seed(seed)
    kw = dict(input_dim=cfg.action_dim, output_dim=cfg.action_dim, horizon=cfg.horizon,
              n_obs_steps=cfg.n_obs_steps, cond_dim=cfg.obs_dim, n_layer=cfg.n_layer,
              n_head=cfg.n_head, n_emb=cfg.n_emb, p_drop_emb=cfg.p_drop_emb,
              p_drop_attn=cfg.p_drop_attn, causal_attn=True, time_as_cond=True,
              obs_as_cond=True, n_cond_layers=0)
    notes = ""
    wavelet = name.startswith("DP-Wavelet")
    wkw = dict(scaler="attn", converter="conv", kernel_width=3)  # the official Push-T run
    if name == "DP-T":
        model = off.TransformerForDiffusion(**kw)
    elif name == "DP-Wavelet":
        model = off.waveletnet_for_diffusion.WaveletNetForDiffusion(**kw, **wkw)
        notes = f"as shipped: wavelet blocks get n_head={cfg.n_emb} (head size 1)"
    elif name == "DP-Wavelet-4h":
        with wavelet_heads(off.waveletnet_for_diffusion, cfg.n_head):
            model = off.waveletnet_for_diffusion.WaveletNetForDiffusion(**kw, **wkw)
        notes = f"wavelet blocks patched to n_head={cfg.n_head}"
    else:
        raise ValueError(f"unknown DP trunk {name!r}")
    model = model.to(device)
    model.train()
    params = _n_params(model)
    ema = off.EMAModel(copy.deepcopy(model), update_after_step=0, inv_gamma=1.0, power=0.75,
                       min_value=0.0, max_value=0.9999)
    opt = model.configure_optimizers(learning_rate=1e-4, weight_decay=0.1, betas=(0.9, 0.95))
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, _cosine_with_warmup(cfg.warmup_steps, cfg.total_steps))
    mask_gen = off.LowdimMaskGenerator(action_dim=cfg.action_dim, obs_dim=0,
                                       max_n_obs_steps=cfg.n_obs_steps, fix_obs_steps=True,
                                       action_visible=False).to(device)
    noise_sched = off.make_noise_scheduler(cfg.num_train_timesteps)
    net = model if compile_mode is None else torch.compile(
        model, mode=None if compile_mode == "default" else compile_mode)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    obs = (torch.rand(pool, batch, cfg.horizon, cfg.obs_dim, generator=gen) * 512).to(device)
    act = (torch.rand(pool, batch, cfg.horizon, cfg.action_dim, generator=gen) * 512).to(device)
    # LinearNormalizer stand-in: per-dimension affine to [-1, 1] (what its normalize computes)
    o_scale, o_off = torch.full((cfg.obs_dim,), 2 / 512, device=device), torch.tensor(-1.0)
    a_scale, a_off = torch.full((cfg.action_dim,), 2 / 512, device=device), torch.tensor(-1.0)
    o_off, a_off = o_off.to(device), a_off.to(device)

    def step(i: int) -> Any:
        nobs = obs[i % pool] * o_scale + o_off
        traj = act[i % pool] * a_scale + a_off
        cond = nobs[:, :cfg.n_obs_steps, :]
        condition_mask = mask_gen(traj.shape)
        noise = torch.randn(traj.shape, device=traj.device)
        t = torch.randint(0, noise_sched.config.num_train_timesteps, (traj.shape[0],),
                          device=traj.device).long()
        noisy = noise_sched.add_noise(traj, noise, t)
        loss_mask = ~condition_mask
        noisy[condition_mask] = traj[condition_mask]
        out = net(noisy, t, cond)
        pred = out[0] if wavelet else out
        loss = F.mse_loss(pred, noise, reduction="none") * loss_mask.type(pred.dtype)
        loss = loss.reshape(loss.shape[0], -1).mean(dim=1).mean()
        if wavelet:
            loss = loss + cfg.wavelet_weight * out[1] + cfg.wavelet_weight * out[2]
        loss.backward()
        opt.step()
        opt.zero_grad()
        sched.step()
        ema.step(model)
        return loss

    return StepSetup(step=step, params=params, notes=notes)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_setup(setup: StepSetup, device: str, *, warmup: int, steps: int) -> dict:
    """First step (compile) time, then `warmup` more, then the median of `steps` timed steps,
    each waited for by a device synchronisation (the official loops read the loss every step)."""
    def sync(_: Any) -> None:
        _sync(device)

    loss, first = timed(lambda: setup.step(0), wait=sync)
    for i in range(1, warmup):
        setup.step(i)
    _sync(device)
    times = []
    for i in range(steps):
        loss, seconds = timed(lambda i=i: setup.step(warmup + i), wait=sync)
        times.append(seconds)
    med = statistics.median(times)
    times.sort()
    return {"compile_s": first, "ms_per_step": 1e3 * med, "final_loss": float(loss.item()),
            "ms_p10": 1e3 * times[len(times) // 10], "ms_p90": 1e3 * times[(9 * len(times)) // 10]}


def torch_info(args: argparse.Namespace, off: Official) -> dict:
    """Device, versions, official commits/sources and stand-ins of a torch run."""
    if args.device.startswith("cuda"):
        dev = f"cuda:{torch.cuda.get_device_name(0)}"
    else:
        cpu = platform.processor() or platform.machine()
        dev = f"cpu:{cpu} ({torch.get_num_threads()} threads)"
    return {"torch_device": dev, "torch": torch.__version__,
            "cuda": getattr(torch.version, "cuda", None), "tf32": bool(args.tf32),
            "official_commits": off.commits, "official_sources": off.sources,
            "standins": off.standins}


def run_torch(args: argparse.Namespace, on_row: Callable[[dict], None] | None = None,
              on_info: Callable[[dict], None] | None = None) -> tuple[list[dict], dict]:
    """Every torch (trunk, batch, impl); returns (rows, info). `on_row(row)` after each."""
    require_torch()
    device = args.device
    if device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = bool(args.tf32)
        torch.backends.cudnn.allow_tf32 = bool(args.tf32)
    if args.threads:
        torch.set_num_threads(args.threads)
    off = load_official(args.official)
    info = torch_info(args, off)
    if on_info:
        on_info(info)
    rows = []
    for group, name, cfg in torch_cases(args.preset):
        if args.trunks and name not in args.trunks:
            continue
        batches = args.bet_batches if group.startswith("BeT") else [args.dp_batch]
        for batch in batches:
            for impl in args.impls:
                mode = args.compile_mode if impl == "compile" else None
                row = {"group": group, "name": name, "impl": f"torch-{impl}", "batch": batch,
                       "framework": f"torch {torch.__version__}"}
                if mode:
                    row["compile_mode"] = mode
                try:
                    build = build_bet if group.startswith("BeT") else build_dp
                    setup = build(off, name, cfg, batch, device, compile_mode=mode)
                    row.update(params=setup.params, notes=setup.notes)
                    row.update(time_setup(setup, device, warmup=args.warmup,
                                          steps=args.timed_steps))
                    row["samples_per_s"] = batch / (row["ms_per_step"] / 1e3)
                    print(f"{group:12s} {name:14s} {row['impl']:14s} batch {batch:5d} "
                          f"{row['samples_per_s']:10.0f} samples/s "
                          f"({row['ms_per_step']:.2f} ms/step, {setup.params / 1e6:.2f} M params, "
                          f"first step {row['compile_s']:.1f} s)", flush=True)
                except Exception as e:  # noqa: BLE001 - report, keep going (torch.compile)
                    first = str(e).splitlines()[0] if str(e) else ""
                    row.update(error=f"{type(e).__name__}: {first}"[:300],
                               samples_per_s=None, ms_per_step=None)
                    print(f"{group:12s} {name:14s} {row['impl']:14s} batch {batch:5d} FAILED: "
                          f"{row['error']}", flush=True)
                    if args.verbose:
                        traceback.print_exc()
                rows.append(row)
                if on_row:
                    on_row(row)
                if impl == "compile":
                    torch._dynamo.reset()
                if device.startswith("cuda"):
                    torch.cuda.empty_cache()
    return rows, info


# ----------------------------------------------------------------------------- wpjax side


def _wpjax_batches(args: argparse.Namespace, group: str) -> list[int]:
    return args.bet_batches if group.startswith("BeT") else [args.dp_batch]


def run_wpjax(args: argparse.Namespace, on_row: Callable[[dict], None] | None = None,
              on_info: Callable[[dict], None] | None = None) -> tuple[list[dict], str]:
    """bench.train's cases (and batches as the torch side) in this process; (rows, jax device)."""
    # read when JAX's GPU backend starts, below: share the GPU with torch
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    import jax

    jdev = device_label()
    if on_info:
        on_info({"jax_device": jdev, "jax": jax.__version__})

    wanted = None if not args.trunks else {WPJAX_NAME.get(n, n) for n in args.trunks}
    rows = []
    for group, name, pcfg, tcfg, od, ad, make in selected_train_cases(args.preset, wanted):
        for batch in _wpjax_batches(args, group):
            row = {"group": group, "name": name, "impl": "wpjax", "batch": batch,
                   "framework": f"jax {jax.__version__}"}
            try:
                r = time_train_case(pcfg, dataclasses.replace(tcfg, batch_size=batch), od, ad,
                                    make_policy=make, chunk=args.wpjax_chunk,
                                    repeats=args.wpjax_repeats)
                row.update(r)
                print(f"{group:12s} {name:14s} {'wpjax':14s} batch {batch:5d} "
                      f"{r['samples_per_s']:10.0f} samples/s ({r['ms_per_step']:.2f} ms/step, "
                      f"compile {r['compile_s']:.0f} s)", flush=True)
            except Exception as e:  # noqa: BLE001
                row.update(error=f"{type(e).__name__}: {e}"[:300], samples_per_s=None,
                           ms_per_step=None)
                print(f"{group:12s} {name:14s} wpjax FAILED: {row['error']}", flush=True)
                if args.verbose:
                    traceback.print_exc()
            rows.append(row)
            if on_row:
                on_row(row)
    return rows, jdev


def run_wpjax_subprocess(args: argparse.Namespace) -> tuple[list[dict], str]:
    """The same, in a child process (when JAX and torch don't share one process well)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "experiments.bench.official", "--wpjax-only", "--out", tmp,
               "--bet-batches", *map(str, args.bet_batches), "--dp-batch", str(args.dp_batch),
               "--wpjax-chunk", str(args.wpjax_chunk), "--wpjax-repeats", str(args.wpjax_repeats),
               "--preset", args.preset]
        if args.trunks:
            cmd += ["--trunks", *args.trunks]
        subprocess.run(cmd, cwd=REPO, check=True)
        res = json.loads((Path(tmp) / "bench_torch.json").read_text())
    return res["rows"], res.get("jax_device", "")


# ----------------------------------------------------------------------------- tables


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def to_markdown(result: dict) -> str:
    """bench.train's columns (trunk cell names the implementation) + a wpjax/torch ratio table."""
    rows = result["rows"]
    ok = {(r["group"], r["name"], r["impl"], r["batch"]): r for r in rows if not r.get("error")}
    head = [f"Device {result.get('torch_device') or result.get('jax_device')}"
            + (f", JAX {result['jax_device']}" if result.get("jax_device")
               and result.get("torch_device") else "")
            + (f"; torch {result['torch']}, TF32 {'on' if result.get('tf32') else 'off'}"
               if result.get("torch") else ""), "",
            "| config | trunk | params (M) | batch | ms/step | samples/s | vs baseline |",
            "|---|---|---|---|---|---|---|"]
    for r in rows:
        label = f"{r['name']} [{r['impl']}]"
        if r.get("error"):
            head.append(f"| {r['group']} | {label} | - | {r['batch']} | - | failed: "
                        f"{r['error'][:80].replace('|', '/')} | - |")
            continue
        b = ok.get((r["group"], BASELINE.get(r["name"], ""), r["impl"], r["batch"]))
        if r["impl"] == "wpjax" and r["name"] == "DP-Wavelet":
            b = ok.get((r["group"], "DP-T", "wpjax", r["batch"]))
        ratio = (f"{r['samples_per_s'] / b['samples_per_s']:.2f}x" if b else
                 ("baseline" if r["name"] not in BASELINE else "-"))
        params = r.get("params")
        head.append(f"| {r['group']} | {label} | {_fmt(params and params / 1e6, '.2f')} | "
                    f"{r['batch']} | {r['ms_per_step']:.2f} | {r['samples_per_s']:.0f} | {ratio} |")
    wp = {(r["group"], r["name"], r["batch"]): r for r in rows
          if r["impl"] == "wpjax" and not r.get("error")}
    pairs = [(r, wp.get((r["group"], WPJAX_NAME.get(r["name"], r["name"]), r["batch"])))
             for r in rows if r["impl"].startswith("torch") and not r.get("error")]
    pairs = [(t, w) for t, w in pairs if w]
    if pairs:
        how = "merged runs" if result.get("merged_from") else "same run"
        head += ["", f"wpjax vs the official PyTorch code, {how} (ratio of samples/s):", "",
                 "| config | trunk | batch | torch impl | torch samples/s | wpjax samples/s |"
                 " wpjax / torch |", "|---|---|---|---|---|---|---|"]
        for t, w in pairs:
            head.append(f"| {t['group']} | {t['name']} | {t['batch']} | {t['impl']} | "
                        f"{t['samples_per_s']:.0f} | {w['samples_per_s']:.0f} | "
                        f"{w['samples_per_s'] / t['samples_per_s']:.2f}x |")
    if result.get("standins"):
        head += ["", "Stand-ins: " + "; ".join(result["standins"])]
    return "\n".join(head)


# ----------------------------------------------------------------------------- CLI


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.official", description=__doc__,
                           epilog=cli.EPILOG, formatter_class=argparse.RawTextHelpFormatter)
    cuda = torch is not None and torch.cuda.is_available()
    p.add_argument("--device", default="cuda" if cuda else "cpu",
                   help="torch device (default: cuda when available, else cpu)")
    cli.bench_preset_flag(p)
    p.add_argument("--impls", nargs="+", choices=["eager", "compile"], default=["eager", "compile"],
                   help="torch execution modes (default: eager compile)")
    p.add_argument("--compile-mode", default="default", dest="compile_mode",
                   choices=["default", "reduce-overhead", "max-autotune",
                            "max-autotune-no-cudagraphs"],
                   help="torch.compile mode for --impls compile (default: default)")
    cli.trunks_flag(p, ALL_NAMES)
    cli.retired_flags(p, {"--quick": "now --preset quick", "--only": "now --trunks",
                          "--steps": "now --timed-steps"})
    p.add_argument("--bet-batches", type=cli.positive_int, nargs="+", default=None,
                   dest="bet_batches",
                   help="BeT kitchen batch sizes (default 64 1024; --preset quick: 8)")
    p.add_argument("--dp-batch", type=cli.positive_int, default=None, dest="dp_batch",
                   help="DP Push-T batch size (default 256; --preset quick: 8)")
    p.add_argument("--warmup", type=cli.nonneg_int, default=20,
                   help="untimed steps after the first (default 20)")
    p.add_argument("--timed-steps", type=cli.positive_int, default=100, dest="timed_steps",
                   help="timed optimiser steps (median is kept; default 100)")
    p.add_argument("--tf32", action="store_true",
                   help="allow TF32 matmuls/convs on CUDA (off by default, as in torch)")
    p.add_argument("--threads", type=cli.nonneg_int, default=0,
                   help="torch CPU threads (0: torch default)")
    p.add_argument("--official", type=Path, default=OFFICIAL,
                   help="folder holding Wavelet_Policy/ and diffusion_policy/ "
                        f"(default {OFFICIAL})")
    p.add_argument("--also-wpjax", action="store_true", dest="also_wpjax",
                   help="also time bench.train's wpjax cases (same batches) for the ratio")
    p.add_argument("--wpjax-only", action="store_true", dest="wpjax_only",
                   help="time only the wpjax cases (no torch needed)")
    p.add_argument("--wpjax-subprocess", action="store_true", dest="wpjax_subprocess",
                   help="with --also-wpjax: run the wpjax cases in a child process")
    p.add_argument("--wpjax-chunk", type=cli.positive_int, default=20, dest="wpjax_chunk",
                   help="wpjax optimiser steps per timed chunk (bench.train --chunk)")
    p.add_argument("--wpjax-repeats", type=cli.positive_int, default=5, dest="wpjax_repeats",
                   help="wpjax timed chunks, median kept (bench.train --repeats)")
    p.add_argument("--merge", type=Path, nargs="+", default=None,
                   help="no run: merge these bench_torch.json (or bench_train.json) files into "
                        "one table (rows without 'impl' count as wpjax)")
    p.add_argument("--verbose", action="store_true", help="print tracebacks of failures")
    p.add_argument("--out", type=Path, default=None, help="folder for bench_torch.{md,json}")
    return p


def resolve(args: argparse.Namespace) -> argparse.Namespace:
    """Fill batch defaults that depend on --preset."""
    if args.bet_batches is None:
        args.bet_batches = [8] if args.preset == "quick" else [64, 1024]
    if args.dp_batch is None:
        args.dp_batch = 8 if args.preset == "quick" else 256
    return args


def save(result: dict, out: Path | None) -> str:
    """Markdown of `result`; written with the JSON into `out` (if given)."""
    table = to_markdown(result)
    if out:
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_torch.md").write_text(table + "\n")
        (out / "bench_torch.json").write_text(json.dumps(result, indent=2))
    return table


def run(args: argparse.Namespace) -> dict:
    """Run the requested sides; returns {"rows": [...], device info...}.

    With `--out`, the files are rewritten after every row, so a crash keeps what was measured.
    """
    result: dict[str, Any] = {
        "rows": [], "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "commit": _commit(REPO), "host_cpus": os.cpu_count()}

    def on_row(row: dict) -> None:
        result["rows"].append(row)
        save(result, args.out)

    if not args.wpjax_only:
        run_torch(args, on_row, result.update)
        save(result, args.out)
    if args.also_wpjax or args.wpjax_only:
        if args.wpjax_subprocess and not args.wpjax_only:
            rows, jdev = run_wpjax_subprocess(args)
            result["rows"] += rows
        else:
            _, jdev = run_wpjax(args, on_row, result.update)
        result["jax_device"] = jdev
        save(result, args.out)
    return result


def merge(files: list[Path]) -> dict:
    """One result of several runs' JSON files: rows concatenated, metadata from the first."""
    result: dict[str, Any] = {"rows": [], "merged_from": [str(f) for f in files]}
    for f in files:
        res = json.loads(Path(f).read_text())
        for k, v in res.items():
            if k != "rows":
                result.setdefault(k, v)
        if "device" in res and "impl" not in (res["rows"] or [{}])[0]:  # bench_train.json
            result.setdefault("jax_device", res["device"])
        result["rows"] += [{"impl": "wpjax", **r} for r in res["rows"]]
    return result


def main(argv: list[str] | None = None) -> None:
    """Run and print (optionally save) the tables."""
    cli.user_errors_exit("python -m experiments.bench.official", lambda: _main(argv))


def _main(argv: list[str] | None) -> None:
    args = resolve(parser().parse_args(argv))
    if args.merge:
        print(save(merge(args.merge), args.out))
        return
    if not args.wpjax_only:
        require_torch()
    print(save(run(args), args.out))


if __name__ == "__main__":
    main()
