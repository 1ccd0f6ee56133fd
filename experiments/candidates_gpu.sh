#!/usr/bin/env bash
# The candidate table of docs/results.md on one GPU: each candidate of experiments/candidates.py
# (and the paper's method) is a noise-robustness study on one prepared pipeline, its two heads in
# two processes sharing the card; then each study aggregates (tables, figures, summary.json) and
# the table is printed. Each call resumes what RES holds (episodes.jsonl per policy), so a run cut
# by the call's limit goes on in the next call.
#
# Usage: [STUDY_ARGS=...] [CANDIDATES="constant ema ..."] bash experiments/candidates_gpu.sh \
#          RES [BUDGET_S]
# RES/pipeline/<method>/ must be prepared (noise_robustness.py --prepare-only, any machine).
set -u
res=${1:?usage: candidates_gpu.sh RES [BUDGET_S]}
budget=${2:-540}
end=$(( $(date +%s) + budget ))
left() { echo $(( end - $(date +%s) > 1 ? end - $(date +%s) : 1 )); }
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
study_args=${STUDY_ARGS:---epochs 1200 --eval-every 100 --seeds 0 1 2 --base.eval.episodes 256 --base.eval.backend mjx --base.eval.batch 1536}
names=${CANDIDATES:-constant ema cosine ema_cosine act_recipe paper}
mkdir -p "$res/logs"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee "$res/logs/devices.txt"
nvidia-smi -L 2>/dev/null | tee -a "$res/logs/devices.txt"

flags() {  # the study flags of candidate $1 ("paper": the paper's method word, no candidate)
  if [ "$1" = paper ]; then echo "--methods paper"; else python3 experiments/candidates.py flags "$1"; fi
}
echo "== train $(date -u +%T)"
for name in $names; do
  for i in 0 1; do
    timeout "$(left)" python3 experiments/noise_robustness.py --pipeline "$res/pipeline" \
      --out "$res/$name" $study_args $(flags "$name") --shard "$i/2" \
      >> "$res/logs/${name}_w$i.log" 2>&1 &
  done
done
wait
echo "== aggregate $(date -u +%T)"
for name in $names; do
  timeout "$(left)" python3 experiments/noise_robustness.py --pipeline "$res/pipeline" \
    --out "$res/$name" $study_args $(flags "$name") >> "$res/logs/${name}_aggregate.log" 2>&1
  echo "$name rc=$? $(date -u +%T)"
done
python3 experiments/candidates.py table "$res" | tee "$res/candidate_table.md"
