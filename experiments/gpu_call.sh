#!/usr/bin/env bash
# One device call of the study answer (docs/results.md): optionally the study benchmark
# (BENCH=1), then experiments/candidates_gpu.sh on the prepared pipelines (PIPELINE/<method>,
# carried in) without its aggregation (done afterwards on any machine: noise_robustness.py
# --aggregate-only), then the results packed into $OUT (checkpoints and the compilation cache
# left behind). Usage: [CANDIDATES=...] [STUDY_ARGS=...] [JOBS=3] \
#   bash experiments/gpu_call.sh RES PIPELINE BUDGET_S
set -u
res=${1:?usage: gpu_call.sh RES PIPELINE BUDGET_S}
pipeline=${2:?usage: gpu_call.sh RES PIPELINE BUDGET_S}
budget=${3:-540}
start=$(date +%s)
mkdir -p "$OUT" "$res"
nvidia-smi -L | tee "$OUT/devices.txt"
if [ -n "${BENCH:-}" ]; then
  timeout 170 python3 benchmarks/bench_study.py --seeds 3 --noise 0 1 --episodes 256 --paper \
    --head latent 2>&1 | tee "$OUT/bench_study.log" | tail -12
fi
left=$(( budget - ($(date +%s) - start) - 20 ))
AGGREGATE=0 bash experiments/candidates_gpu.sh "$res" "$pipeline" "$left" > "$OUT/candidates.log" 2>&1
tail -40 "$OUT/candidates.log"
grep -h "episodes/s\|diagnostics of" "$res"/logs/*_w*.log | tail -8
# back: 8 files of 16 MiB at most (unpack with `cat results.tgz.* | tar xz`)
tar czf - --exclude='checkpoints' --exclude='jax_cache' "$res" | split -b 15M - "$OUT/results.tgz."
ls -la "$OUT"
