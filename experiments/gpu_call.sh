#!/usr/bin/env bash
# One device call of the study answer (docs/results.md): the study benchmark, then the candidate
# table on the prepared default-scale pipelines (results/gpu_study/pipeline/<method>, carried in),
# then the results packed into $OUT (policy checkpoints and the prior's frames left behind).
# Usage: bash experiments/gpu_call.sh RES BUDGET_S
set -u
res=${1:?usage: gpu_call.sh RES BUDGET_S}
budget=${2:-540}
start=$(date +%s)
mkdir -p "$OUT"
nvidia-smi -L | tee "$OUT/devices.txt"
if [ -n "${BENCH:-}" ]; then
  timeout 170 python3 benchmarks/bench_study.py --seeds 3 --noise 0 1 --episodes 256 --paper \
    --head latent 2>&1 | tee "$OUT/bench_study.log" | tail -12
fi
left=$(( budget - ($(date +%s) - start) - 25 ))
bash experiments/candidates_gpu.sh "$res" "$left" > "$OUT/candidates.log" 2>&1
tail -40 "$OUT/candidates.log"
# back: 8 files of 16 MiB at most (unpack with `cat results.tgz.* | tar xz`)
tar czf - --exclude='checkpoints' --exclude='pipeline' "$res" | split -b 15M - "$OUT/results.tgz."
ls -la "$OUT"
