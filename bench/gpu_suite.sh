#!/usr/bin/env bash
# The GPU benchmark rows of BENCHMARKS.md, on any CUDA machine where the package is installed
# (pip install -e '.[gpu]', or '.[cuda13]': README, "Installing"). Runs the named parts in the
# order given (default all). Results land in $OUT (default out/gpu_suite): suite.log (every
# JSON line and table), gpu.txt, render_gpu.npz (parity: compare with a CPU render using
# bench/render_parity.py --compare), sweep_base.json.
#   usage: bash bench/gpu_suite.sh [parity] [render] [render_cull] [env] [env4096] [env16k] [latency] [speed] [sweep] [sweep_bf16] [phases] [record] [models] | all
#   each run is capped at $T seconds (default 100; TR, TE, TS, TP, TREC per part);
#   RTASKS: the record part's tasks (default reach)
set -uo pipefail
OUT=${OUT:-out/gpu_suite}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -c "import jax, mujoco; print(jax.__version__, mujoco.__version__, jax.devices())" 2>&1 | grep -v warp
T=${T:-100}
run() {
  echo "### $* ($(date +%T), cap ${T:-100} s)" | tee -a "$OUT/suite.log"
  timeout "${T:-100}" python3 "$@" 2>&1 | grep -v -E "warp|^$" | tee -a "$OUT/suite.log" | tail -8
  echo "### rc=${PIPESTATUS[0]} (124: hit the cap)" | tee -a "$OUT/suite.log"
}
part_parity() {
run bench/render_parity.py --save "$OUT/render_gpu.npz" --n 16 --size 64
}
part_render() {
T=${TR:-45} run bench/render_throughput.py --batch 4096 --size 64 --scene panda --seconds 3
T=${TR:-45} run bench/render_throughput.py --batch 1024 --size 64 --scene panda --seconds 3
T=${TR:-45} run bench/render_throughput.py --batch 1024 --size 128 --scene panda --seconds 3
T=${TR:-45} run bench/render_throughput.py --batch 4096 --size 128 --scene panda --seconds 3
}
part_render_cull() {
T=${TR:-45} run bench/render_throughput.py --batch 4096 --size 64 --scene panda --seconds 3 --cull-tile 8
T=${TR:-45} run bench/render_throughput.py --batch 4096 --size 128 --scene panda --seconds 3 --cull-tile 8
}
part_env() {
run bench/env_throughput.py --batch 4096 --steps 20
run bench/env_throughput.py --batch 1024 --steps 20
}
part_env4096() {
T=75 run bench/env_throughput.py --batch 4096 --steps 20
}
part_env16k() {
T=${TE:-120} run bench/env_throughput.py --batch 16384 --steps 10 --reps 1
}
part_latency() {
T=120 run bench/module_latency.py --preset base --n 100
}
part_speed() {
run bench/module_latency.py --preset base --n 100
T=150 run bench/rollout_throughput.py --preset base --batch 400 --interval 4 --steps 50 --reps 1
}
part_sweep() {   # cold unless SWEEP_CACHE names a compilation-cache dir
HIRT_JAX_CACHE_DIR=${SWEEP_CACHE:-off} T=${TS:-420} run bench/eval_sweep.py --preset base --episodes 50 --batch-size 64 --json "$OUT/sweep_base.json"
}
part_sweep_bf16() {   # the same sweep with the models computing in bfloat16 (params stay float32)
HIRT_JAX_CACHE_DIR=${SWEEP_CACHE:-off} T=${TS:-420} run bench/eval_sweep.py --preset base --episodes 50 --batch-size 64 --set compute_dtype=bfloat16 --json "$OUT/sweep_base_bf16.json"
}
part_phases() {   # one base rollout program: trace + lower vs XLA compile, cold
HIRT_JAX_CACHE_DIR=off T=${TP:-150} run bench/compile_phases.py --preset base --task reach --batch 50
}
part_record() {
T=${TREC:-90} run -m envs_mjx.record --tasks ${RTASKS:-reach} --episodes-per-task 50 --batch 64 --split seen --out "$OUT/record" --no-progress
}
part_models() {
run bench/train_throughput.py --preset base --batch-size 256 --steps 20
run bench/train_throughput.py --preset base --batch-size 256 --steps 20 --paths device --set compute_dtype=bfloat16
run bench/vlm_interval_cost.py --vlm model --preset base --batch 256
}
ALL="parity render env env16k speed sweep record models"   # env4096 / latency: subsets of env / speed
for p in ${*:-all}; do
  if [[ $p == all ]]; then for q in $ALL; do "part_$q"; done
  elif declare -F "part_$p" >/dev/null; then "part_$p"
  else echo "unknown part $p (have: $ALL)"; fi
done
ls -la "$OUT"
