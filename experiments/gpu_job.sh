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
#   | continue:P[:N] (one segment of a run that moves between machines, runs/wipe-P-$PRESET: its state comes in from
#     $CARRY_IN (default carry/) as wipe-P-$PRESET.tgz or .tgz.NN parts, or it starts with N steps (default
#     20 000); trains for TL (default: what LIMIT leaves less EVAL_RESERVE, 240 s), evaluates the newest
#     checkpoint on EPS episodes (seed EVAL_SEED), adds a row to the run's ledger.jsonl (experiments/run_ledger.py)
#     and writes the state (newest checkpoint, config, metrics, ledger) to $STATE_OUT (default $R/state) in
#     parts of 15 MB. PRESET (compact), OBS (the preset's; "state" renders nothing), DATA (data/wipe), VIDEOS (0).)
#   | loop_rate[:P] (experiments/bench/train_loop_rate.py on data/wipe: sampler, step and wait patterns apart)
#   | probe[:P[:steps[:scenes]]] (experiments/localization_probe.py, batch 64; scenes 0 = fresh draws)
#   | speed[:ROWS] (experiments/bench/speed_rows.py: the speed goals' rows, comma-separated, default all;
#     ANCHOR=path/to/torch_anchor.py adds the PyTorch anchor in the same call; results in $R/speed.json)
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
      make_demos data/wipe wipe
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
    continue)
      # one segment of a run that moves between machines: bring its state in from $CARRY_IN, train until
      # the time limit, evaluate the newest checkpoint, add a ledger row, write the state out in 15 MB parts
      P=$a; pre=${PRESET:-compact}; name=wipe-$P-$pre${OBS:+-$OBS}; run=runs/$name; data=${DATA:-data/wipe}
      cin=${CARRY_IN:-carry}; sout=${STATE_OUT:-$R/state}
      if [ ! -d "$run/checkpoints" ] && ls "$cin/$name.tgz"* > /dev/null 2>&1; then
        mkdir -p runs && cat "$cin/$name.tgz"* | tar xzf - -C runs && log "state of $name brought in from $cin"; fi
      if [ "${OBS:-}" = state ]; then make_demos "$data" wipe --no-render; else make_demos "$data" wipe; fi
      from=$(python3 "$(dirname "$0")/run_ledger.py" step "$run"); t_seg=$(date +%s)
      tl=${TL:-$(( $(left) - ${EVAL_RESERVE:-240} ))}; [ "$tl" -lt 30 ] && tl=30  # a too-short LIMIT still trains a little
      if [ "$from" -gt 0 ]; then
        python3 -m foarjax.train --out "$run" --resume --time-limit "$tl" --log-every 50 --quiet >> "$R/train_$name.log" 2>&1
      else
        python3 -m foarjax.train --task wipe --policy "$P" --preset "$pre" ${OBS:+--obs "$OBS"} --steps "${b:-20000}" \
          --data "$data" --out "$run" --train.ema=True --ckpt-every 500 --log-every 50 --time-limit "$tl" --seed 0 \
          --quiet ${TRAIN_ARGS:-} > "$R/train_$name.log" 2>&1
      fi
      log "train from step $from rc=$?"; tail -8 "$R/train_$name.log"
      to=$(python3 "$(dirname "$0")/run_ledger.py" step "$run"); ev=$run/eval-$to
      if [ ! -f "$ev/metrics.json" ]; then
        python3 -m foarjax.rollout --ckpt "$run" --episodes "${EPS:-200}" --batch "${EPS:-200}" --videos "${VIDEOS:-0}" \
          --seed "${EVAL_SEED:-0}" --out "$ev" --quiet ${EVAL_ARGS:-} > "$R/eval_$name.log" 2>&1
        log "eval of step $to rc=$?"; tail -12 "$R/eval_$name.log"; fi
      python3 "$(dirname "$0")/run_ledger.py" append "$run" --from-step "$from" --wall $(( $(date +%s) - t_seg )) \
        --device "$R/device.txt" --eval "$ev/metrics.json" > /dev/null
      mkdir -p "$R/$name" && cp "$ev/metrics.json" "$R/$name/eval-$to.json" 2>/dev/null
      python3 "$(dirname "$0")/run_ledger.py" table "$run" --out "$R/$name/ledger.md"
      mkdir -p "$sout" && rm -f "$sout/$name.tgz"*
      tar czf "$sout/$name.tgz" -C runs "$name/config.json" "$name/metrics.jsonl" "$name/ledger.jsonl" \
        "$name/checkpoints/ckpt_$to" && split_parts "$sout/$name.tgz"
      log "state of $name at step $to written to $sout: $(ls "$sout" | grep -c "^$name.tgz") file(s)" ;;
    speed)
      # the speed goals of docs/performance.md in one call (experiments/bench/speed_rows.py), the PyTorch
      # anchor beside them when $ANCHOR names its script (copy ../shared/bench/torch_anchor.py into a carried folder)
      timeout $(( $(left) - 5 )) python3 experiments/bench/speed_rows.py --rows "${a:-anchor,paper,small,demos,compile,eval1000}" \
        ${ANCHOR:+--anchor "$ANCHOR"} --limit $(( $(left) - 20 )) --out "$R/speed.json" > "$R/speed.log" 2>&1
      log "speed rc=$?"; tail -24 "$R/speed.log" ;;
    *) log "unknown stage $st" ;;
  esac
  pack
done
log "all done"
