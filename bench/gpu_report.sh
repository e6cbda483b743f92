#!/usr/bin/env bash
# The `gpu` recipe's report on one GPU, in resumable slices (each phase capped, so a call of
# under ten minutes can run one or several): record the recipe's demos once, train the runs of
# RUNS side by side (a killed run continues from its latest checkpoint on the next call),
# evaluate each on reporting and selection seeds, draw one run's learning curve. State lives
# in $W; results are packed into $OUT/report.tgz after every phase, and each trained run's
# best checkpoint into $OUT/ckpt-RUN.tgz (`hirt_jax.checkpoint.pack_run`, a few MB), so that
# another machine can evaluate it: name the folder holding those files in CKPTS, and a run
# missing from $W is unpacked from there (as trained) before the first phase (its best step
# only: the learning curve and `select` need the run where it trained).
# `select` chooses each run's checkpoint by success instead of validation loss: its kept
# checkpoints on selection seeds (`hirt_jax.experiments.learning_curve`, into $W/curves/RUN),
# then the one with the most successes (`selected_step`) on reporting seeds, every split of
# SPLITS (into $W/evals/RUN-selected-reporting[-SPLIT]); that step is packed into
# $OUT/ckpt-RUN-selected.tgz (unpack it into a folder of its own to evaluate it elsewhere).
#   usage: bash bench/gpu_report.sh record | train CAP_S | eval CAP_S | curve CAP_S | select CAP_S ...   (in order)
#   env: W (out/gpu_report), OUT ($W/out), TASKS (reach,button,push),
#        EPS demos per task (the recipe's, 1000,push=4000; one count for every family: 1000),
#        FRONT_VIEW of the demos (scene; table: envs_mjx.env.EnvConfig.front_view), ACTION_NOISE
#        DART noise std (m) of the demos (0),
#        RUNS "name:train.py flags;..." (HiRT and RT-1, training seed 0),
#        STEPS (the recipe's), EVAL_EPS episodes per task (64), SEEDS seed ranges to evaluate on
#        ("reporting selection"; a lever sweep: "selection"), SPLITS scene splits to evaluate on
#        ("seen"; e.g. "seen unseen-scene unseen-combo"), EVAL_PROCS worker processes per
#        evaluation (eval.py's default), CURVE_RUN (hirt-s0), CKPTS (none),
#        CALL_S the whole command's wall-time limit in seconds (none): each capped phase gets at
#        most what is left of it less 30 s for packing, so a slow recording shortens the
#        training instead of the call ending before the results are packed
set -uo pipefail
args=("$@")   # every phase checked before any work
for ((i = 0; i < ${#args[@]}; i++)); do
  case ${args[i]} in
    record) ;;
    train|eval|curve|select) [[ ${args[i+1]:-} =~ ^[0-9]+$ ]] || { echo "${args[i]} needs a cap in seconds, e.g. '${args[i]} 300'"; exit 2; }; i=$((i + 1));;
    *) echo "unknown phase '${args[i]}' (have: record, train CAP_S, eval CAP_S, curve CAP_S, select CAP_S)"; exit 2;;
  esac
done
[[ ${CALL_S:-0} =~ ^[0-9]+$ ]] || { echo "CALL_S='$CALL_S': want the call's limit in whole seconds, e.g. CALL_S=590"; exit 2; }
W=${W:-out/gpu_report}; OUT=${OUT:-$W/out}; mkdir -p "$W/logs" "$OUT"
TASKS=${TASKS:-reach,button,push}; EVAL_EPS=${EVAL_EPS:-64}; CURVE_RUN=${CURVE_RUN:-hirt-s0}
SEEDS=${SEEDS:-reporting selection}; SPLITS=${SPLITS:-seen}
RUNS=${RUNS:-"hirt-s0:--variant hirt --seed 0;rt1-s0:--variant rt1 --seed 0"}
STEPS_FLAG=${STEPS:+--steps $STEPS}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
T0=$(date +%s); el() { echo "[t=$(( $(date +%s) - T0 ))s] $*"; }
CALL_S=${CALL_S:-0}
# A phase's cap: its own, or what is left of CALL_S less 30 s for packing (0: no time left).
cap() {
  local c=$1 left
  if [ "$CALL_S" -gt 0 ]; then left=$(( CALL_S - ($(date +%s) - T0) - 30 )); [ "$left" -lt "$c" ] && c=$left; fi
  [ "$c" -gt 0 ] && echo "$c" || echo 0
}
names() { echo "$RUNS" | tr ';' '\n' | cut -d: -f1; }
record() {
  if [ -f "$W/demos/meta.json" ] && grep -q '"complete": true' "$W/demos/meta.json"; then el "demos kept"; return; fi
  el record
  local eps=${EPS:-$(python -c "from hirt_jax import recipes; print(recipes.get_recipe('gpu').episodes_per_task)")}
  [ -n "$eps" ] || { echo "EPS is unset and the gpu recipe's demo counts could not be read: pip install -e . (or set EPS)"; exit 2; }
  python -m envs_mjx.record --tasks "$TASKS" --episodes-per-task "$eps" --batch 500 --image-size 64 --front-view "${FRONT_VIEW:-scene}" --action-noise "${ACTION_NOISE:-0}" \
    --out "$W/demos" --no-progress > "$W/logs/record.log" 2>&1
  tail -2 "$W/logs/record.log"; el recorded
}
train() {
  IFS=';' read -ra specs <<< "$RUNS"
  for spec in "${specs[@]}"; do
    n=${spec%%:*}; flags=${spec#*:}
    [ -f "$W/runs/$n/trained" ] && continue
    resume=""; [ -d "$W/runs/$n/checkpoints" ] && resume="--resume"
    # shellcheck disable=SC2086
    ( timeout "$1" python train.py --recipe gpu --data "$W/demos" --out "$W/runs/$n" $resume $STEPS_FLAG \
        --no-progress --eval-episodes 0 $flags < /dev/null >> "$W/logs/$n.train.log" 2>&1 && touch "$W/runs/$n/trained" ) &
  done
  wait; el trained
  for n in $(names); do echo "$n finished: $([ -f "$W/runs/$n/trained" ] && echo yes || echo no)"; done
}
evaluate() {
  # One split at a time (its runs and seed ranges side by side), all within the cap: each
  # evaluation compiles a program per task on the host's CPUs, so starting every split at
  # once slows them all and a cap can end the phase with none finished.
  local deadline=$(( $(date +%s) + $1 ))
  for n in $(names); do [ -f "$W/runs/$n/trained" ] || echo "$n: not trained to its last step yet"; done
  for split in $SPLITS; do
    local left=$(( deadline - $(date +%s) )); [ "$left" -gt 0 ] || break
    for n in $(names); do
      [ -f "$W/runs/$n/trained" ] || continue
      for seeds in $SEEDS; do
        e=$n-$seeds; [ "$split" = seen ] || e=$e-$split
        [ -f "$W/evals/$e/results.json" ] && continue
        timeout "$left" python eval.py --ckpt "$W/runs/$n" --seeds $seeds --split "$split" --episodes "$EVAL_EPS" \
          --batch-size "$EVAL_EPS" --intervals 1 ${EVAL_PROCS:+--processes $EVAL_PROCS} --out "$W/evals/$e" \
          > "$W/logs/$e.eval.log" 2>&1 &
      done
    done
    wait
  done
  el evaluated
  for f in "$W"/logs/*.eval.log; do [ -f "$f" ] && { echo "== $(basename "$f")"; tail -14 "$f"; }; done
}
curve() {
  [ -f "$W/curve/learning_curve.json" ] || timeout "$1" python -m hirt_jax.experiments.learning_curve \
    --run "$W/runs/$CURVE_RUN" --episodes "$EVAL_EPS" --out "$W/curve" \
    --title "HiRT tiny, gpu recipe, $TASKS, demos per task ${EPS:-of the recipe}" > "$W/logs/curve.log" 2>&1
  tail -5 "$W/logs/curve.log"; el curve
}
selected_step() { sed -n 's/.*"selected_step": *\([0-9][0-9]*\).*/\1/p' "$W/curves/$1/learning_curve.json"; }
select_by_success() {
  local deadline=$(( $(date +%s) + $1 )) left step
  for n in $(names); do
    [ -f "$W/runs/$n/trained" ] || { echo "$n: not trained to its last step yet"; continue; }
    [ -f "$W/curves/$n/learning_curve.json" ] && continue
    left=$(( deadline - $(date +%s) )); [ "$left" -gt 0 ] || break
    timeout "$left" python -m hirt_jax.experiments.learning_curve --run "$W/runs/$n" --episodes "$EVAL_EPS" \
      --out "$W/curves/$n" > "$W/logs/$n.curve.log" 2>&1 &
  done
  wait
  for split in $SPLITS; do
    left=$(( deadline - $(date +%s) )); [ "$left" -gt 0 ] || break
    for n in $(names); do
      [ -f "$W/curves/$n/learning_curve.json" ] || continue
      step=$(selected_step "$n")
      [ -n "$step" ] || { echo "$n: no selected_step in $W/curves/$n/learning_curve.json"; continue; }
      e=$n-selected-reporting; [ "$split" = seen ] || e=$e-$split
      [ -f "$W/evals/$e/results.json" ] && continue
      timeout "$left" python eval.py --ckpt "$W/runs/$n/checkpoints/$step" --seeds reporting --split "$split" \
        --episodes "$EVAL_EPS" --batch-size "$EVAL_EPS" --intervals 1 ${EVAL_PROCS:+--processes $EVAL_PROCS} \
        --out "$W/evals/$e" > "$W/logs/$e.eval.log" 2>&1 &
    done
    wait
  done
  el selected
  for n in $(names); do
    [ -f "$W/curves/$n/learning_curve.json" ] || continue
    step=$(selected_step "$n")
    echo "$n: selected step $step"
    [ -n "$step" ] && [ ! -f "$OUT/ckpt-$n-selected.tgz" ] && py_ckpt pack_run "$W/runs/$n" "$OUT/ckpt-$n-selected.tgz" "$step" > /dev/null \
      && echo "$n: step $step packed into $OUT/ckpt-$n-selected.tgz"
  done
}
py_ckpt() { python -c "import sys; from envs_mjx import runtime; runtime.setup(); from hirt_jax import checkpoint as C; print(getattr(C, sys.argv[1])(*sys.argv[2:]))" "$@"; }
restore() {
  for n in $(names); do
    if [ ! -d "$W/runs/$n" ] && [ -n "${CKPTS:-}" ] && [ -f "$CKPTS/ckpt-$n.tgz" ]; then
      py_ckpt unpack_run "$CKPTS/ckpt-$n.tgz" "$W/runs" > /dev/null && touch "$W/runs/$n/trained" && el "$n unpacked from $CKPTS"
    fi
  done
}
pack() {
  for n in $(names); do
    if [ -f "$W/runs/$n/trained" ] && [ ! -f "$OUT/ckpt-$n.tgz" ]; then
      echo "$n: best step $(py_ckpt pack_run "$W/runs/$n" "$OUT/ckpt-$n.tgz") packed into $OUT/ckpt-$n.tgz"
    fi
  done
  tar czf "$OUT/report.tgz" "$W/logs" "$W"/runs/*/metrics.jsonl "$W"/runs/*/config.json "$W/evals" "$W/curve" "$W/curves" 2>/dev/null
}
nvidia-smi -L 2>/dev/null
restore
while [ $# -gt 0 ]; do
  phase=$1
  if [ "$phase" = record ]; then record; shift
  else
    c=$(cap "$2"); shift 2
    if [ "$c" -eq 0 ]; then el "$phase skipped: CALL_S=$CALL_S leaves no time for it"; continue; fi
    [ "$CALL_S" -gt 0 ] && el "$phase: cap $c s"
    case $phase in
      train) train "$c";;
      eval) evaluate "$c";;
      curve) curve "$c";;
      select) select_by_success "$c";;
    esac
  fi
  pack
done
el done
