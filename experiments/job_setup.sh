# Sourced by the job scripts (gpu_job.sh, state_study.sh): the results folder and its pack, the time left,
# log lines with the job's clock, and the device and versions written to $R/device.txt.
#   after sourcing: $R (RESULTS, default results/), $PACK, left (s of LIMIT, default 600), pack, log,
#   split_parts FILE (cuts FILE into FILE.00, FILE.01, ... of 15 MB when larger; `cat FILE.* > FILE` joins),
#   make_demos DIR TASK [FLAGS] (50 demos, seeds 0-49, into DIR unless it holds a dataset; FLAGS e.g. --no-render)
set -u
T0=$(date +%s); LIMIT=${LIMIT:-600}
R=${RESULTS:-results}; PACK=${PACK:-$R.tgz}; mkdir -p "$R"
left() { echo $((LIMIT - ($(date +%s) - T0))); }
pack() { tar czf "$PACK.tmp" -C "$R" . && mv "$PACK.tmp" "$PACK"; }
log() { echo "[job $(( $(date +%s) - T0 ))s] $*"; }
split_parts() {
  if [ "$(stat -c %s "$1")" -gt 15000000 ]; then split -b 15000000 -d "$1" "$1." && rm "$1"; fi
}
make_demos() {
  local dir=$1 task=$2; shift 2
  if [ -f "$dir/meta.json" ]; then log "demos in $dir exist, reused"; return; fi
  python3 -m foarjax.demos --task "$task" --num 50 --batch 50 --seed 0 --out "$dir" --quiet "$@" \
    > "$R/demos_$(basename "$dir").log" 2>&1
  log "demos rc=$?"; tail -25 "$R/demos_$(basename "$dir").log"
}
export PYTHONUNBUFFERED=1 PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD

nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$R/device.txt" 2>/dev/null
python3 -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)" \
  | tee -a "$R/device.txt"
