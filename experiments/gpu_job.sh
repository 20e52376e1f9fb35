#!/bin/bash
# The GPU job behind docs/results.md and docs/performance.md: stages run in order, each one's logs and
# small outputs collected under RESULTS (default results/) and packed into PACK (default RESULTS.tgz) after
# every stage, so a job cut off by its time limit keeps what finished. Datasets and runs that already
# exist are reused.
#
#   bash experiments/gpu_job.sh demos train:rise:auto eval:rise openloop:rise
#   TL=300 bash experiments/gpu_job.sh demos train:foar:auto:aug eval:foar-aug openloop:foar-aug
#   bash experiments/gpu_job.sh bench_policy_b240 bench_sim
#
# stages: demos | train:P[:N|auto][:aug|:noaug] | eval:R[:on|off|phi1|detect] (rollout --reactive) | openloop:R | bench_policy_b240 | bench_sim | sim_contact
#   | loop_rate[:P] (experiments/bench/train_loop_rate.py on data/wipe: sampler, step and wait patterns apart)
#   | probe[:P[:steps[:scenes]]] (experiments/localization_probe.py, batch 64; scenes 0 = fresh draws)
#   (P a policy, R a run name: P, P-aug or P-noaug; runs live in runs/wipe-R, demos in data/wipe)
# env: RESULTS; LIMIT (s, the job's own budget: later stages get what is left, default 600);
#   EVAL_ARGS (more rollout flags); TL (train time limit, s, default 200; a run it cuts short continues with RESUME=1 in a later call on the
#   same machine, e.g. RESUME=1 bash experiments/gpu_job.sh train:foar:8145 eval:foar); EPS (eval episodes, 200); OL_FRAMES (256);
#   SIM_TASKS, SIM_ENVS, SIM_START, SIM_CENVS (bench_sim / sim_contact); BP_LIMIT (bench_policy_b240 cap, s)
source "$(dirname "$0")/job_setup.sh"

for st in "$@"; do
  log "stage $st (left $(left) s)"
  IFS=: read -r kind a b c <<< "$st"
  case $kind in
    demos)
      if [ -f data/wipe/meta.json ]; then log "demos exist, reused"; else
        python3 -m foarjax.demos --task wipe --num 50 --batch 50 --seed 0 --out data/wipe --quiet > "$R/demos.log" 2>&1
        log "demos rc=$?"; tail -25 "$R/demos.log"; fi
      cp data/wipe/demos_summary.json "$R/" 2>/dev/null ;;
    train)
      P=$a; N=${b:-auto}; extra=""; name=wipe-$P
      # spatial augmentation is off by default; ":aug" turns it on, ":noaug" names the default explicitly
      if [ "${c:-}" = noaug ]; then extra="--pipeline.augment.spatial=False"; name=wipe-$P-noaug; fi
      if [ "${c:-}" = aug ]; then extra="--pipeline.augment.spatial=True"; name=wipe-$P-aug; fi
      if [ -d "runs/$name/checkpoints" ] && [ "${RESUME:-0}" = 1 ]; then
        steps=""; [ "$N" != auto ] && steps="--steps $N"
        python3 -m foarjax.train --out "runs/$name" --resume $steps --time-limit "${TL:-200}" --log-every 50 --quiet \
          >> "$R/train_$name.log" 2>&1
        log "train (resumed) rc=$?"; tail -14 "$R/train_$name.log"
      elif [ -d "runs/$name/checkpoints" ]; then log "run $name exists, reused"; else
        python3 -m foarjax.train --task wipe --policy "$P" --preset small --steps "$N" --time-limit "${TL:-200}" \
          --data data/wipe --out "runs/$name" --train.batch_size=64 --train.ema=True --log-every 50 --quiet \
          $extra > "$R/train_$name.log" 2>&1
        log "train rc=$?"; tail -14 "$R/train_$name.log"; fi
      mkdir -p "$R/$name"; cp "runs/$name/config.json" "runs/$name/metrics.jsonl" "runs/$name/loss.png" "$R/$name/" ;;
    eval)
      name=wipe-$a; mode=${b:-on}; ev=eval; [ "$mode" != on ] && ev=eval-$mode
      python3 -m foarjax.rollout --ckpt "runs/$name" --episodes "${EPS:-200}" --batch "${EPS:-200}" --videos 1 \
        --reactive "$mode" --out "runs/$name/$ev" --quiet ${EVAL_ARGS:-} > "$R/${ev}_$name.log" 2>&1
      log "eval rc=$?"; tail -30 "$R/${ev}_$name.log"
      python3 experiments/eval_breakdown.py "runs/$name/$ev/metrics.json" --out "runs/$name/$ev/breakdown.json" \
        > "$R/breakdown_${ev}_$name.md" 2>&1; cat "$R/breakdown_${ev}_$name.md"
      mkdir -p "$R/$name/$ev"; cp runs/"$name"/$ev/*.json runs/"$name"/$ev/*.png "$R/$name/$ev/" ;;
    openloop)
      name=wipe-$a; mkdir -p "$R/$name"
      python3 -m foarjax.openloop --ckpt "runs/$name" --frames "${OL_FRAMES:-256}" --out "$R/$name/openloop.json" \
        > "$R/openloop_$name.log" 2>&1
      log "openloop rc=$?"; tail -12 "$R/openloop_$name.log" ;;
    bench_policy_b240)
      timeout "${BP_LIMIT:-480}" python3 experiments/bench/policy.py --preset paper --batch 240 --points 20000 \
        --repeats 5 --sample-repeats 0 --sparse-points --out "$R/policy_paper_b240.json" > "$R/bench_policy_b240.log" 2>&1
      log "bench_policy rc=$?"; tail -12 "$R/bench_policy_b240.log" ;;
    bench_sim)
      timeout $(( $(left) - 15 )) python3 experiments/bench/sim.py --tasks "${SIM_TASKS:-wipe}" \
        --envs "${SIM_ENVS:-1,8,64,512,4096,8192}" --steps 10 --reps 2 --threads "$(nproc)" --out "$R/sim_envs.json" \
        > "$R/bench_sim.log" 2>&1
      log "bench_sim rc=$?"; tail -40 "$R/bench_sim.log" ;;
    sim_contact)
      timeout $(( $(left) - 15 )) python3 experiments/bench/sim.py --tasks "${SIM_TASKS:-peel,chop}" \
        --envs "${SIM_CENVS:-8192}" --steps 10 --reps 2 --render off --start-step "${SIM_START:-60}" \
        --threads "$(nproc)" --out "$R/sim_contact.json" > "$R/sim_contact.log" 2>&1
      log "sim_contact rc=$?"; tail -20 "$R/sim_contact.log" ;;
    loop_rate)
      P=${a:-foar}
      timeout $(( $(left) - 10 )) python3 experiments/bench/train_loop_rate.py --data data/wipe --policy "$P" \
        --steps 200 --out "$R/loop_rate_$P.json" > "$R/loop_rate_$P.log" 2>&1
      log "loop_rate rc=$?"; tail -9 "$R/loop_rate_$P.log" ;;
    probe)
      P=${a:-rise}; N=${b:-4000}; S=${c:-50}
      timeout $(( $(left) - 10 )) python3 experiments/localization_probe.py --policy "$P" --preset small --steps "$N" \
        --batch 64 --scenes "$S" --eval-every 500 --out "$R/probe_${P}_$S" > "$R/probe_${P}_$S.log" 2>&1
      log "probe rc=$?"; tail -12 "$R/probe_${P}_$S.log" ;;
    *) log "unknown stage $st" ;;
  esac
  pack
done
log "all done"
