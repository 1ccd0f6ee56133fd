#!/usr/bin/env bash
# The candidate table of docs/results.md on one GPU: each candidate of experiments/candidates.py
# (and the paper's method) is a noise-robustness study on one prepared pipeline. Every
# (candidate, head) is one job; JOBS of them share the card at a time, with one persistent
# compilation cache (the evaluation and diagnostics programs are the same for every candidate of
# a head). AGGREGATE=1 then aggregates each study (tables, figures, summary.json) and prints the
# table; with AGGREGATE=0 do that later on any machine (noise_robustness.py --aggregate-only).
# A job cut by the budget resumes in the next call from what RES holds (episodes.jsonl and the
# checkpoints of each policy).
#
# SHARDS="0" trains the latent heads alone (shard 0 of 2): for candidates whose options the
# direct head does not read (latent_reg, latent_noise, smooth_vae: tests/test_latent_terms.py),
# the direct head of the "constant" study is the same run.
# Usage: [STUDY_ARGS=...] [CANDIDATES="constant ema ..."] [JOBS=3] [AGGREGATE=1] [SHARDS="0 1"] \
#          bash experiments/candidates_gpu.sh RES PIPELINE [BUDGET_S]
# PIPELINE/<method>/ must be prepared (noise_robustness.py --prepare-only, any machine), and
# PIPELINE_<suffix>/default/ for a candidate that changes the VAE (candidates.py PIPELINES).
set -u
res=${1:?usage: candidates_gpu.sh RES PIPELINE [BUDGET_S]}
pipeline=${2:?usage: candidates_gpu.sh RES PIPELINE [BUDGET_S]}
budget=${3:-540}
end=$(( $(date +%s) + budget ))
left() { echo $(( end - $(date +%s) > 1 ? end - $(date +%s) : 1 )); }
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$res/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
study_args=${STUDY_ARGS:---epochs 1200 --eval-every 100 --seeds 0 1 2 --base.eval.episodes 256 --base.eval.backend mjx --base.eval.batch 1536 --base.policy-train.epoch-unit act}
names=${CANDIDATES:-constant ema cosine ema_cosine latent_reg latent_noise act_recipe paper}
jobs=${JOBS:-3}
mkdir -p "$res/logs"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee "$res/logs/devices.txt"
nvidia-smi -L 2>/dev/null | tee -a "$res/logs/devices.txt"

flags() {  # the study flags of candidate $1 ("paper": the paper's method word, no candidate)
  if [ "$1" = paper ]; then echo "--methods paper"; else python3 experiments/candidates.py flags "$1"; fi
}
pipe() {  # the prepared pipeline of candidate $1 (experiments/candidates.py PIPELINES)
  if [ "$1" = paper ]; then echo "$pipeline"; else python3 experiments/candidates.py pipeline "$1" "$pipeline"; fi
}
job() {  # one head of candidate $1 (shard $2 of 2), within the budget left
  timeout "$(left)" python3 experiments/noise_robustness.py --pipeline "$(pipe "$1")" \
    --out "$res/$1" $study_args $(flags "$1") --shard "$2/2" >> "$res/logs/${1}_w$2.log" 2>&1
  echo "$1 shard $2 rc=$? $(date -u +%T)"
}
export -f job flags pipe left
export res pipeline study_args end
echo "== train $(date -u +%T), $jobs jobs at a time"
for name in $names; do for i in ${SHARDS:-0 1}; do echo "$name $i"; done; done |
  xargs -P "$jobs" -L 1 bash -c 'job "$0" "$1"'
if [ "${AGGREGATE:-1}" = 1 ]; then
  echo "== aggregate $(date -u +%T)"
  for name in $names; do
    timeout "$(left)" python3 experiments/noise_robustness.py --pipeline "$(pipe "$name")" \
      --out "$res/$name" $study_args $(flags "$name") --aggregate-only \
      >> "$res/logs/${name}_aggregate.log" 2>&1
    echo "$name aggregate rc=$? $(date -u +%T)"
  done
  python3 experiments/candidates.py table "$res" | tee "$res/candidate_table.md"
fi
