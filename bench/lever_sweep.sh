#!/usr/bin/env bash
# Lever sweep on one GPU: record demos once, train one run per line of a lever file at the same
# time (small models leave most of a GPU idle), evaluate every run on selection seeds, and print
# one line per run (steps, samples/s, validation losses, success and failure counts per task).
#   usage: bash bench/lever_sweep.sh [LEVER_FILE]   (default bench/levers_reach_button.txt)
#   each line of LEVER_FILE: NAME TRAIN.PY-FLAGS...  (added to --recipe $RECIPE)
#   env: RECIPE (gpu), TASKS (reach,button), EPS demos per task (1000), FRONT_VIEW of the demos
#        (scene; table: envs_mjx.env.EnvConfig.front_view), STEPS (4000),
#        TRAIN_S cap per run in seconds (270), RECORD_S / EVAL_S caps of those phases (170 / 150),
#        EVAL_EPS episodes per task (64), OUT (out/levers)
set -uo pipefail
LEVERS=${1:-bench/levers_reach_button.txt}
OUT=${OUT:-out/levers}; mkdir -p "$OUT/logs"
RECIPE=${RECIPE:-gpu}; TASKS=${TASKS:-reach,button}; EPS=${EPS:-1000}; STEPS=${STEPS:-4000}
TRAIN_S=${TRAIN_S:-270}; RECORD_S=${RECORD_S:-170}; EVAL_S=${EVAL_S:-150}; EVAL_EPS=${EVAL_EPS:-64}
WORK=${WORK:-$OUT/work}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
T0=$(date +%s); el() { echo "[t=$(( $(date +%s) - T0 ))s] $*"; }
nvidia-smi -L 2>/dev/null
el record
timeout "$RECORD_S" python -m envs_mjx.record --tasks "$TASKS" --episodes-per-task "$EPS" --batch 500 --image-size 64 --front-view "${FRONT_VIEW:-scene}" \
  --out "$WORK/demos" --no-progress > "$OUT/logs/record.log" 2>&1 || { tail -20 "$OUT/logs/record.log"; exit 1; }
tail -1 "$OUT/logs/record.log"; el recorded
while read -r name flags; do
  [ -z "$name" ] || [ "${name#\#}" != "$name" ] && continue
  # shellcheck disable=SC2086
  timeout "$TRAIN_S" python train.py --recipe "$RECIPE" --tasks "$TASKS" --data "$WORK/demos" \
    --out "$WORK/runs/$name" --no-progress --eval-episodes 0 --steps "$STEPS" $flags \
    < /dev/null > "$OUT/logs/$name.train.log" 2>&1 &
done < "$LEVERS"
wait; el trained
for d in "$WORK"/runs/*; do
  n=$(basename "$d")
  timeout "$EVAL_S" python eval.py --ckpt "$d" --seeds selection --episodes "$EVAL_EPS" --batch-size "$EVAL_EPS" \
    --intervals 1 --out "$WORK/evals/$n" -q > "$OUT/logs/$n.eval.log" 2>&1 &
done
wait; el evaluated
python - "$WORK" "$OUT/summary.json" <<'PY'
import glob, json, os, sys
work, dest = sys.argv[1:]
out = {}
for d in sorted(glob.glob(f"{work}/runs/*")):
    n = os.path.basename(d)
    mp, rp = f"{d}/metrics.jsonl", f"{work}/evals/{n}/results.json"
    m = [json.loads(line) for line in open(mp)] if os.path.exists(mp) else []
    r = json.load(open(rp)) if os.path.exists(rp) else None
    out[n] = {"metrics": m, "eval": r}
    vals = [(x["step"], round(x["val_loss"], 3)) for x in m if x.get("val_loss") is not None]
    sps = round(m[-1].get("samples_per_s", 0)) if m else None
    print(n, "steps", m[-1]["step"] if m else None, "samples/s", sps, "val", vals)
    for rec in (r or {}).get("records", []):
        print("   ", rec["task"], f"{rec['successes']}/{rec['episodes']}", rec.get("failures"))
json.dump(out, open(dest, "w"))
PY
el done
