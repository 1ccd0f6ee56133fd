#!/usr/bin/env bash
# The paper-scale studies (noise robustness over 1,200 epochs; error vs number of demos at 500
# epochs) on one GPU, staged into calls that each end within BUDGET_S seconds.
#
# Usage: [SCALE=paper] [NOISE_ARGS=...] [DEMOS_ARGS=...] [NOISE_WORKERS=...] \
#        bash experiments/paper_gpu.sh RESULTS_DIR [BUDGET_S] [WORKERS] [PACK_TAR]
#
# NOISE_ARGS / DEMOS_ARGS: more flags for experiments/noise_robustness.py / num_demos.py (e.g. the
# paper's epochs, seeds and episodes on a smaller prepared pipeline: SCALE=default with
# NOISE_ARGS="--epochs 1200 --eval-every 100 --seeds 0 1 2 --base.eval.episodes 256
# --base.eval.backend mjx"). A RESULTS_DIR/pipeline prepared elsewhere (its VAE finished and its
# vae_cover.json written; one folder per method word, RESULTS_DIR/pipeline/<method>) is used as it
# is, without its prior's frames.
#
# Each call resumes whatever RESULTS_DIR holds: the prepared pipeline (prior -> VAE -> demos ->
# cover), then WORKERS processes share the GPU, each training its shard of the policies
# (noise-robustness jobs first), with evaluations written to each policy's episodes.jsonl as they
# happen. When every policy is done, the studies aggregate (tables, figures, summary.json).
# With PACK_TAR, the folder is packed for the trip back (PACK_TAR.aa, .ab, ... of 15 MiB; unpack
# with `cat PACK_TAR.* | tar x`) without the prior's frames (the finished
# VAE does not need them) and without policy checkpoints (a policy cut off mid-run is trained
# again from the start on the next call; a finished one is known by its episodes.jsonl).
set -u
res=${1:?usage: paper_gpu.sh RESULTS_DIR [BUDGET_S] [WORKERS] [PACK_TAR]}
budget=${2:-540}
workers=${3:-6}
pack=${4:-}
end=$(( $(date +%s) + budget ))
left() { echo $(( end - $(date +%s) > 1 ? end - $(date +%s) : 1 )); }
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
mkdir -p "$res/logs"
common=(--scale "${SCALE:-paper}" --pipeline "$res/pipeline")
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee "$res/logs/devices.txt"
nvidia-smi -L 2>/dev/null | tee -a "$res/logs/devices.txt"

echo "== prepare $(date -u +%T)"
timeout "$(left)" python3 experiments/noise_robustness.py "${common[@]}" --out "$res/noise" \
  ${NOISE_ARGS:-} --prepare-only >> "$res/logs/prepare.log" 2>&1
echo "prepare rc=$? $(date -u +%T)"; tail -5 "$res/logs/prepare.log"

if ls "$res"/pipeline/*/vae_cover.json >/dev/null 2>&1; then  # one pipeline per method
  echo "== $workers workers $(date -u +%T)"
  # noise robustness has one job per head (a head's seeds train together, vmapped): 2 workers
  half=${NOISE_WORKERS:-$(( workers > 2 ? 2 : 1 ))}
  for i in $(seq 0 $(( half - 1 ))); do
    timeout "$(left)" python3 experiments/noise_robustness.py "${common[@]}" --out "$res/noise" \
      ${NOISE_ARGS:-} --shard "$i/$half" >> "$res/logs/noise_w$i.log" 2>&1 &
  done
  rest=$(( workers - half > 0 ? workers - half : 0 ))
  for i in $(seq 0 $(( rest - 1 ))); do  # none when NOISE_WORKERS takes them all
    timeout "$(left)" python3 experiments/num_demos.py "${common[@]}" --out "$res/num_demos" \
      ${DEMOS_ARGS:-} --shard "$i/$rest" >> "$res/logs/num_demos_w$i.log" 2>&1 &
  done
  wait
  echo "workers done $(date -u +%T)"
  for study in noise_robustness num_demos; do
    if [ $study = noise_robustness ]; then dir=$res/noise; args=${NOISE_ARGS:-}
    else dir=$res/num_demos; args=${DEMOS_ARGS:-}; fi
    echo "== aggregate $study $(date -u +%T)"
    timeout "$(left)" python3 "experiments/$study.py" "${common[@]}" --out "$dir" $args \
      >> "$res/logs/aggregate_$study.log" 2>&1
    echo "rc=$?"; grep -v "^epoch" "$res/logs/aggregate_$study.log" | tail -30
  done
fi
for f in "$res"/noise/*/policy_*/episodes.jsonl "$res"/num_demos/*/policy_*/episodes.jsonl; do
  [ -f "$f" ] && echo "$f $(wc -l < "$f") rows"
done

if [ -n "$pack" ]; then
  for ckpts in "$res"/pipeline/*/vae/checkpoints; do
    [ -d "$ckpts" ] && ls -d "$ckpts"/*/ 2>/dev/null | sort -V | head -n -1 | xargs -r rm -rf
  done
  tar cf - --exclude=prior.npz --exclude='policy_*/checkpoints' -C "$(dirname "$res")" \
    "$(basename "$res")" | split -b 15M - "$pack."
  ls -la "$pack".*
fi
