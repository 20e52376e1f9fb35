#!/bin/bash
# The state-observation force study of docs/results.md (FoAR against RISE and the fusion variants, state
# mode, no camera), as named stages on one machine (a GPU or the CPU). Each stage's logs and small outputs
# go under RESULTS (default results/) and are packed into PACK (default RESULTS.tgz) after every stage, so
# a job cut off by its time limit keeps what finished. Datasets and runs that already exist are reused.
#
#   bash experiments/state_study.sh demos:wipe train:wipe:foar train:wipe:rise eval:wipe:foar::1000 eval:wipe:rise::1000
#   bash experiments/state_study.sh train:wipe:force_token eval:wipe:force_token eval:wipe:foar:off curve:wipe:foar
#   TRAIN_ARGS=--train.batch_size=256 bash experiments/state_study.sh bench:wipe:foar bench:wipe:rise steps:wipe:120 \
#       train:wipe:foar train:wipe:rise eval:wipe:foar::1000 eval:wipe:rise::1000      # one GPU job, equal steps
#
# stages: demos:T (50 demos of task T without rendering, seeds 0-49, into data/T-state; see EXPERT)
#   | train:T:P[:N] (policy P, preset state, N steps (default STEPS), EMA, a checkpoint every 1000 steps,
#     into runs/T-P-state; TL caps its time, RESUME=1 continues a cut run)
#   | eval:T:P[:MODE[:E]] (rollout --reactive MODE (default on), E episodes (default 200), --seed EVAL_SEED,
#     into runs/T-P-state/eval-MODE-E; then experiments/eval_breakdown.py for wipe)
#   | curve:T:P[:E] (experiments/learning_curve.py over the run's checkpoints, E episodes per point, default 200)
#   | export:T:P (python -m foarjax.export into exports/T/P-state, packed as export_T_P.tgz, cut into parts
#     export_T_P.tgz.NN of 15 MB when larger: `cat export_T_P.tgz.* | tar xz` joins them)
#   | bench:T:P[:B] (experiments/bench/policy.py, preset state, train batch B (default 256), into $R/bench_T_P.json)
#   | steps:T:S[:B] (sets STEPS for the later stages: the step count that the slower of the benched policies
#     (bench:T:P, batch B, default 256) trains in S seconds, in thousands, 2 000 to 20 000; equal steps for all)
# env: RESULTS, PACK, LIMIT (s, the job's budget, default 600), STEPS (default 6000), TL (train time limit, s,
#   default 240), EVAL_SEED (default 0), BATCH (evaluation environments per batch, default: all episodes),
#   EVAL_ARGS (more rollout flags, e.g. "--inference-every 4") with EVAL_TAG (a suffix of the evaluation's
#   folder, e.g. -every4, so evaluations with other flags live side by side),
#   EXPORT_ARGS (more export flags, e.g. "--weights-dtype float16": half the size, for committing or bringing back),
#   TRAIN_ARGS (more train flags, e.g. "--train.batch_size=256 --policy.head_down_dims=(128,256)"),
#   EXPERT (the demos' scripted expert, foarjax.demos --expert: true (default) or ft; with ft the demos go into
#   data/T-state-ft and the runs into runs/T-P-state-ft, so both studies can live side by side; any other
#   value only names the folders, e.g. EXPERT=ft-cn2 trains on data/T-state-ft-cn2 made beforehand with
#   `python -m foarjax.demos --expert ft --contact-noise-mm 2 --no-render --out data/T-state-ft-cn2`),
#   SEED (the training seed, default 0; another seed S trains into runs/T-P-state<EXPERT suffix>-sS, the
#   demos stay the same).
source "$(dirname "$0")/job_setup.sh"
EXPERT=${EXPERT:-true}; sfx=""; [ "$EXPERT" != true ] && sfx=-$EXPERT
SEED=${SEED:-0}; rsfx=$sfx; [ "$SEED" != 0 ] && rsfx=$sfx-s$SEED

for st in "$@"; do
  log "stage $st (left $(left) s)"
  IFS=: read -r kind t p x y <<< "$st"
  run=runs/$t-$p-state$rsfx; data=data/$t-state$sfx
  case $kind in
    demos) make_demos "$data" "$t" --no-render --expert "$EXPERT" ;;
    train)
      if [ -d "$run/checkpoints" ] && [ "${RESUME:-0}" = 1 ]; then
        python3 -m foarjax.train --out "$run" --resume --time-limit "${TL:-240}" --quiet >> "$R/train_$t-$p$rsfx.log" 2>&1
        log "train (resumed) rc=$?"
      elif [ -d "$run/checkpoints" ]; then log "run $run exists, reused"; else
        python3 -m foarjax.train --task "$t" --policy "$p" --preset state --steps "${x:-${STEPS:-6000}}" \
          --data "$data" --out "$run" --train.ema=True --ckpt-every 1000 --ckpt-min-seconds 0 \
          --run.keep_last=20 --log-every 100 --time-limit "${TL:-240}" --seed "$SEED" --quiet ${TRAIN_ARGS:-} \
          > "$R/train_$t-$p$rsfx.log" 2>&1
        log "train rc=$?"; fi
      tail -12 "$R/train_$t-$p$rsfx.log"
      mkdir -p "$R/$t-$p$rsfx"; cp "$run/config.json" "$run/metrics.jsonl" "$run/loss.png" "$R/$t-$p$rsfx/" 2>/dev/null ;;
    eval)
      mode=${x:-on}; eps=${y:-200}; ev=eval-$mode-$eps${EVAL_TAG:-}
      python3 -m foarjax.rollout --ckpt "$run" --episodes "$eps" --batch "${BATCH:-$eps}" --reactive "$mode" \
        --seed "${EVAL_SEED:-0}" --videos 0 --out "$run/$ev" --quiet ${EVAL_ARGS:-} > "$R/${ev}_$t-$p$rsfx.log" 2>&1
      log "eval rc=$?"; tail -24 "$R/${ev}_$t-$p$rsfx.log"
      mkdir -p "$R/$t-$p$rsfx/$ev"; cp "$run/$ev/metrics.json" "$R/$t-$p$rsfx/$ev/" 2>/dev/null
      if [ "$t" = wipe ]; then
        python3 experiments/eval_breakdown.py "$run/$ev/metrics.json" --out "$R/$t-$p$rsfx/$ev/breakdown.json" \
          > "$R/$t-$p$rsfx/$ev/breakdown.md" 2>&1; cat "$R/$t-$p$rsfx/$ev/breakdown.md"; fi ;;
    curve)
      eps=${x:-200}
      python3 experiments/learning_curve.py "$run" --episodes "$eps" --batch "${BATCH:-$eps}" --seed "${EVAL_SEED:-0}" \
        --out "$R/$t-$p$rsfx/curve.json" > "$R/curve_$t-$p$rsfx.log" 2>&1
      log "curve rc=$?"; tail -12 "$R/curve_$t-$p$rsfx.log" ;;
    export)
      rm -rf "exports/$t/$p-state$rsfx"; mkdir -p "exports/$t"
      python3 -m foarjax.export --ckpt "$run" --out "exports/$t/$p-state$rsfx" ${EXPORT_ARGS:-} > "$R/export_$t-$p$rsfx.log" 2>&1
      log "export rc=$?"; tail -3 "$R/export_$t-$p$rsfx.log"
      tar czf "export_${t}_$p$rsfx.tgz" -C exports "$t/$p-state$rsfx"
      split_parts "export_${t}_$p$rsfx.tgz" ;;
    bench)
      python3 experiments/bench/policy.py --policy "$p" --preset state --state-task "$t" --batch "${x:-256}" \
        --sample-repeats 50 --out "$R/bench_${t}_$p.json" > "$R/bench_$t-$p.log" 2>&1
      log "bench rc=$?"; tail -8 "$R/bench_$t-$p.log" ;;
    steps)
      STEPS=$(python3 - "$R" "$t" "$p" "${x:-256}" <<'PY'
import glob, json, sys
results, task, seconds, batch = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
rates = [json.load(open(f))["train"]["samples_per_s"] for f in glob.glob(f"{results}/bench_{task}_*.json")]
print(max(2000, min(20000, int(min(rates) * seconds / batch) // 1000 * 1000)) if rates else 6000)
PY
)
      export STEPS; log "STEPS=$STEPS (from $(ls "$R"/bench_"$t"_*.json 2>/dev/null | wc -l) bench files, $p s)" ;;
    *) log "unknown stage $st" ;;
  esac
  pack
done
log "all done"
