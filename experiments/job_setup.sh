# Sourced by the job scripts (gpu_job.sh, state_study.sh): the results folder and its pack, the time left,
# log lines with the job's clock, and the device and versions written to $R/device.txt.
#   after sourcing: $R (RESULTS, default results/), $PACK, left (s of LIMIT, default 600), pack, log
set -u
T0=$(date +%s); LIMIT=${LIMIT:-600}
R=${RESULTS:-results}; PACK=${PACK:-$R.tgz}; mkdir -p "$R"
left() { echo $((LIMIT - ($(date +%s) - T0))); }
pack() { tar czf "$PACK.tmp" -C "$R" . && mv "$PACK.tmp" "$PACK"; }
log() { echo "[job $(( $(date +%s) - T0 ))s] $*"; }
export PYTHONUNBUFFERED=1 PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD

nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$R/device.txt" 2>/dev/null
python3 -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)" \
  | tee -a "$R/device.txt"
