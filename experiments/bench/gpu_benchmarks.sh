#!/usr/bin/env bash
# The GPU benchmarks in one command, in priority order, each under its own time limit so that
# one slow or failing part cannot take the others' results with it. Their figures are reported
# in BENCHMARKS.md ("Lifting transforms", "Train step against the official code", "Wavelet
# trunks against their baselines", "Evaluation against the original env", "Sampling options").
#
#   bash experiments/bench/gpu_benchmarks.sh OUT_DIR [PROCESSES]
#
# Writes OUT_DIR/{convimpl-s1,convimpl-s3,torch,eval,eval-bf16,eval-bf16-tanh,
# eval-bf16-tanh-full,eval-bf16-tanh-library,eval-bf16-tanh-nocache,prof-eval,orig,origdp,lift,
# prof,eval-all-contacts,torch-compile,eval-dp-wavelet,eval-dp-wavelet-full,
# eval-dp-wavelet-tanh,origdp-wavelet,origdp-wavelet-tanh,eval-dp-wavelet-reduce,eval-ddpm,
# eval-ddpm-reduce,origdp-wavelet-reduce,origdp-reduce,eval-big,policy,policy-dp-wavelet,
# xla-options-dp-wavelet,xla-options-dp-t}/
# (Markdown + JSON of each tool) and OUT_DIR/log-*.txt.
# Needs torch, einops and the git-ignored .official/ checkout for the PyTorch side, gym-pusht
# for the original env (docs/performance.md says how to install them on a GPU machine).
# PROCESSES (default: nproc) is the original env's process count.
# A persistent XLA compilation cache in runs/jaxcache lets the timed bench.train runs reuse
# the warm-up's compiled programs (the profile compiles anew: it turns command buffers off).
# QUICK=1 runs every step at tiny sizes (a CPU check of this script).
# PACK=FILE.tgz re-packs OUT_DIR into FILE.tgz after every step (so a call cut short still
# returns what finished). SKIP="orig lift" skips those steps; ONLY="orig evalgelu evalbig" runs
# those alone, in the script's order (`convimpl` names the first part's steps, convimpl-s1/-s3).
set -uo pipefail
out=${1:?usage: gpu_benchmarks.sh OUT_DIR [PROCESSES]}
procs=${2:-$(nproc)}
mkdir -p "$out"
# eps: episodes per original-env process; dps: env steps per process with a DP in the loop.
# Shorter samples are noisy (two runs of 4 episodes on one machine differed by up to 11%), and
# these add only seconds to steps that start-up and compiles dominate.
q=() envs=(1024 4096 16384) big=65536 lift=(--batch 1024 --time 4096) eps=40 dps=480 dev=()
if [[ ${QUICK:-0} == 1 ]]; then
  q=(--preset quick) envs=(8 16) big=32 lift=(--batch 4 --time 256) eps=1
  dev=(--device cpu --threads 1) dps=8
fi
export PYTHONUNBUFFERED=1 SDL_VIDEODRIVER=dummy XLA_PYTHON_CLIENT_MEM_FRACTION=0.5
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/runs/jaxcache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0.5

wanted() {  # wanted NAME: NAME (or its part, convimpl for convimpl-s1) is in ONLY or ONLY is
  # empty, and NAME is not in SKIP
  local part=${1%-s[0-9]}
  [[ " ${SKIP:-} " != *" $1 "* ]] || return 1
  [[ -z ${ONLY:-} || " $ONLY " == *" $1 "* || " $ONLY " == *" $part "* ]]
}

step() {  # step NAME SECONDS CMD...: run CMD under a time limit, log to $out/log-NAME.txt
  local name=$1 limit=$2
  shift 2
  if ! wanted "$name"; then echo "== $name: skipped"; return; fi
  local t0=$SECONDS
  timeout "$limit" "$@" 2>&1 | grep --line-buffered -v "Failed to import" > "$out/log-$name.txt"
  echo "== $name: exit ${PIPESTATUS[0]} after $((SECONDS - t0)) s"
  tail -n 25 "$out/log-$name.txt"
  if [[ -n ${PACK:-} ]]; then tar czf "$PACK" -C "$(dirname "$out")" "$(basename "$out")"; fi
}

nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm \
  --format=csv > "$out/gpu.txt" 2>&1 || true
# 0. dilated-conv implementation of the wavelet trunks with 1 and 3 vmapped seeds (conv vs
#    matmul). Their compiles (about 210 s each for DP-Wavelet on an H100 host) first run side
#    by side in background processes (`--compile-only`: no step runs, so little device memory)
#    that fill the persistent cache; the timed runs then go one at a time and find their
#    programs compiled.
if wanted convimpl; then
  t0=$SECONDS
  for s in 1 3; do
    for c in "DP-Wavelet conv" "DP-Wavelet matmul" "WaveletNet conv" "WaveletNet matmul" \
             "DP-T conv" "MinGPT conv"; do
      set -- $c
      XLA_PYTHON_CLIENT_MEM_FRACTION=0.06 timeout 330 python -m experiments.bench.train \
        "${q[@]}" --trunks "$1" --seeds "$s" --conv-impl "$2" --compile-only \
        > "$out/log-warm-$1-$2-s$s.txt" 2>&1 &
    done
  done
  wait
  echo "== convimpl warm-up: $((SECONDS - t0)) s"
  for s in 1 3; do
    step "convimpl-s$s" 120 python -m experiments.bench.train "${q[@]}" --seeds "$s" \
      --conv-impl conv matmul --out "$out/convimpl-s$s"
  done
else
  echo "== convimpl: skipped"
fi
# 1. train step: official PyTorch (eager, TF32 on: JAX's float32 matmul default on Hopper)
#    and wpjax, same process, same batches
step torch 260 python -m experiments.bench.official "${q[@]}" "${dev[@]}" --impls eager --tf32 \
  --timed-steps 50 --warmup 10 --also-wpjax --wpjax-chunk 20 --wpjax-repeats 3 --out "$out/torch"
# 2. MJX Push-T eval throughput, DP-T paper size in the loop
step eval 140 python -m experiments.bench.eval "${q[@]}" --n-envs "${envs[@]}" --env-steps 100 \
  --repeats 2 --out "$out/eval"
# 2a. the same policy sampling in bf16 (SamplingOptions.dtype), and 4x more envs;
#     BF the DDIM-10 bf16 program, G the same with GELU's tanh form (evalgelu's, the base of the
#     A/Bs below)
BF=(--samplers ddim-10 --env-steps 48 --repeats 2 --dtype bfloat16)
G=("${BF[@]}" --gelu tanh)
step evalbf 200 python -m experiments.bench.eval "${q[@]}" --n-envs "${envs[-1]}" "$big" \
  "${BF[@]}" --out "$out/eval-bf16"
# bf16 with GELU's tanh form (SamplingOptions.gelu), the fastest DP-T program
# (BENCHMARKS.md, "Sampling options")
step evalgelu 150 python -m experiments.bench.eval "${q[@]}" --n-envs "$big" \
  "${G[@]}" --out "$out/eval-bf16-tanh"
# the A/B of sampling DP-T on the 9 tokens its executed actions depend on (the default,
# SamplingOptions.truncate) against all 16, as DP (--no-truncate)
step evalfull 150 python -m experiments.bench.eval "${q[@]}" --n-envs "$big" \
  "${G[@]}" --no-truncate --out "$out/eval-bf16-tanh-full"
# the A/B of MJX's 5x5 factorisations as fused arithmetic (wpjax.linalg, PushT's default on a
# GPU; evalgelu) against JAX's cuSOLVER / cuBLAS calls (--library-linalg)
step evallinalg 150 python -m experiments.bench.eval "${q[@]}" --n-envs "$big" \
  "${G[@]}" --library-linalg --out "$out/eval-bf16-tanh-library"
# the A/B of encoding DP-T's observation tokens once per policy call (the default,
# SamplingOptions.condition_cache) against at every denoising step
step evalcache 150 python -m experiments.bench.eval "${q[@]}" --n-envs "$big" \
  "${G[@]}" --no-condition-cache --out "$out/eval-bf16-tanh-nocache"
# 2b. where the eval program's time goes (policy sampling vs env step; command buffers off)
step profeval 120 python -m experiments.bench.profile_eval "${q[@]}" --n-envs "${envs[-1]}" \
  --env-steps 16 --out "$out/prof-eval"
# 3. the original Push-T (pymunk) in CPU processes
step orig 75 python -m experiments.bench.original_env --processes 1 "$procs" --episodes "$eps" \
  --out "$out/orig"
# 3b. the original Push-T in an AsyncVectorEnv with the same DP-T (DDIM-10, DDPM-100) in the loop
step origdp 90 python -m experiments.bench.original_env --policies --samplers ddim-10 ddpm-100 \
  --dp-envs "$procs" --dp-env-steps "$dps" "${q[@]}" --out "$out/origdp"
# 4. lifting bandwidth at 1 GiB, 20 chained round trips per timed call (a device-side loop, so
#    host dispatch drops out), with jaxwt as a baseline where its wheel is carried; the db2
#    halo kernels compile for about 30 s (the whole part: about 72 s on an H200)
step lift 150 python -m experiments.bench.lifting --no-pywt "${lift[@]}" \
  --channels 64 --repeats 5 --loop 20 --wavelets haar db2 --out "$out/lift"
# 5. where the wavelet trunks' step time goes (compiles anew, command buffers off: ~100 s for
#    WaveletNet, ~210 s for DP-Wavelet)
step prof 400 python -m experiments.bench.profile_train "${q[@]}" \
  --trunks MinGPT DP-T WaveletNet DP-Wavelet --depth 3 --out "$out/prof"
# 6. the env with all 34 contact rows in its solve (the A/B of envs.pusht.MAX_CONTACTS)
step evalc 140 python -m experiments.bench.eval "${q[@]}" --n-envs "${envs[@]}" --env-steps 100 \
  --repeats 2 --samplers ddim-10 --max-contacts all --out "$out/eval-all-contacts"
# 7. official PyTorch under torch.compile (its compile happens in the first step)
step torchc 400 python -m experiments.bench.official "${q[@]}" "${dev[@]}" --impls compile --tf32 \
  --timed-steps 30 --warmup 5 --out "$out/torch-compile"
# 8. the paper's own policy in the loop: DP-Wavelet (28 M params) sampling DDIM-10 in bf16 in
#    MJX and in the original env (same processes as origdp), at 16,384 and 65,536 envs
W=(--trunk dp-wavelet "${BF[@]}")
step evalw 300 python -m experiments.bench.eval "${q[@]}" "${W[@]}" \
  --n-envs "${envs[-1]}" "$big" --out "$out/eval-dp-wavelet"
# the A/B of DP-Wavelet sampling on the 9 tokens the executed actions depend on (the default,
# SamplingOptions.truncate) against all 16 (--no-truncate)
step evalwfull 200 python -m experiments.bench.eval "${q[@]}" "${W[@]}" \
  --n-envs "${envs[-1]}" --no-truncate --out "$out/eval-dp-wavelet-full"
# the A/B of GELU's tanh form in DP-Wavelet's feed-forwards at sampling time
# (SamplingOptions.gelu, DPWaveletConfig.gelu) against the trained erf form (evalw)
step evalwtanh 200 python -m experiments.bench.eval "${q[@]}" "${W[@]}" \
  --n-envs "${envs[-1]}" --gelu tanh --out "$out/eval-dp-wavelet-tanh"
OW=(--policies --samplers ddim-10 --trunk dp-wavelet --dtype bfloat16 --dp-envs "$procs"
    --dp-env-steps "$dps" "${q[@]}")
step origdpw 120 python -m experiments.bench.original_env "${OW[@]}" --out "$out/origdp-wavelet"
# the tanh GELU at the original's batch of 16
step origdpwtanh 120 python -m experiments.bench.original_env "${OW[@]}" --gelu tanh \
  --out "$out/origdp-wavelet-tanh"
# 9. the A/B of the attentions' form at sampling time (SamplingOptions.attn_impl):
#    "reduce" (fused broadcast products, no transposes or batched matmuls) against the einsum
#    form, for the two policy-bound cases: DP-Wavelet DDIM-10 (evalw is its baseline) and DP-T
#    DDPM-100 (bf16, tanh GELU, 16,384 envs), each on both sides
step evalwattn 200 python -m experiments.bench.eval "${q[@]}" "${W[@]}" \
  --n-envs "${envs[-1]}" --attn-impl reduce --out "$out/eval-dp-wavelet-reduce"
D=(--samplers ddpm-100 --max-envs-ddpm "${envs[-1]}" --env-steps 48 --repeats 1 --dtype bfloat16
   --gelu tanh --n-envs "${envs[-1]}")
step evalddpm 150 python -m experiments.bench.eval "${q[@]}" "${D[@]}" --out "$out/eval-ddpm"
step evalddpmattn 150 python -m experiments.bench.eval "${q[@]}" "${D[@]}" --attn-impl reduce \
  --out "$out/eval-ddpm-reduce"
step origdpwattn 120 python -m experiments.bench.original_env "${OW[@]}" --attn-impl reduce \
  --out "$out/origdp-wavelet-reduce"
step origdpattn 120 python -m experiments.bench.original_env --policies \
  --samplers ddim-10 ddpm-100 \
  --dp-envs "$procs" --dp-env-steps "$dps" "${q[@]}" --attn-impl reduce --out "$out/origdp-reduce"
# 10. beyond 65,536 envs: does the GPU still gain from a larger batch? DP-T DDIM-10 as
#     evalgelu, 2x and 4x its envs (BENCHMARKS.md, "Sampling options", has the answer).
#     Its own memory fraction: at 262,144 envs the program's buffers take about 42 GB (XLA's
#     buffer assignment), about the 0.5 of an H100 that the other steps get
step evalbig 300 env XLA_PYTHON_CLIENT_MEM_FRACTION=0.9 \
  python -m experiments.bench.eval "${q[@]}" --n-envs $((2 * big)) $((4 * big)) \
  "${G[@]}" --out "$out/eval-big"
# 11. one policy call's time against batch size, each attention form (where the reduce form
#     stops paying: faster at the original's batch of 16, slower over 16,384 envs), for DP-T
#     as the official code samples (float32) and DP-Wavelet in bf16 (BENCHMARKS.md, "Sampling
#     options")
pb=(--batch 1 16 128 1024 8192 --repeats 20) pq=()
if [[ ${QUICK:-0} == 1 ]]; then pb=(--batch 1 4 --repeats 2) pq=(--preset quick); fi
step policy 200 python -m experiments.bench.policy "${pq[@]}" "${pb[@]}" --out "$out/policy"
step policyw 260 python -m experiments.bench.policy "${pq[@]}" "${pb[@]}" --trunk dp-wavelet \
  --dtype bfloat16 --out "$out/policy-dp-wavelet"
# 12. XLA compiler options on one policy call over 16,384 windows, each set compiled as its own
#     program in one process (bench.policy --xla-options): can XLA fuse more of the
#     policy-bound cases' passes between GEMMs? (BENCHMARKS.md, "Sampling options")
X=(default xla_gpu_enable_cublaslt=true xla_gpu_enable_cudnn_layer_norm=true
   xla_gpu_cudnn_gemm_fusion_level=2 xla_gpu_cudnn_gemm_fusion_level=3
   xla_gpu_enable_triton_gemm=false xla_gpu_triton_gemm_any=true
   xla_gpu_experimental_enable_fusion_block_level_rewriter=true
   xla_gpu_experimental_enable_triton_heroless_priority_fusion=true
   xla_gpu_unsupported_enable_triton_multi_output_fusion=true
   xla_gpu_experimental_all_fusions_with_triton=true xla_gpu_exhaustive_tiling_search=true)
xb=(--batch 16384 --repeats 3 --rounds 3)
if [[ ${QUICK:-0} == 1 ]]; then X=(default xla_backend_optimization_level=1) xb=(--batch 4); fi
step xlaopts 300 python -m experiments.bench.policy "${pq[@]}" "${xb[@]}" --attn-impl einsum \
  --trunk dp-wavelet --dtype bfloat16 --xla-options "${X[@]}" --out "$out/xla-options-dp-wavelet"
step xlaoptst 200 python -m experiments.bench.policy "${pq[@]}" "${xb[@]}" --attn-impl einsum \
  --dtype bfloat16 --gelu tanh --xla-options "${X[@]}" --out "$out/xla-options-dp-t"
