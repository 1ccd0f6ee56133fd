#!/usr/bin/env bash
# The GPU benchmarks in one go (the figures in the README come from this script).
# Usage: bash benchmarks/run_gpu.sh OUT_DIR [stage ...]
#   stages: retarget sim vae evaluate latency apriltag tiny (default: the first five)
# Each stage writes OUT_DIR/<stage>.txt and appends its JSON result line (the last line that
# starts with {"bench", benchmarks/common.py) to OUT_DIR/results.jsonl; a failing stage does not
# stop the others. STAGE_TIMEOUT (s, default 300) bounds each stage.
set -u
out=${1:?usage: run_gpu.sh OUT_DIR [stage ...]}
shift
stages=${*:-retarget sim vae evaluate latency}
mkdir -p "$out"
export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_triton_gemm_any=true"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee "$out/devices.txt"
nvidia-smi -L | tee -a "$out/devices.txt"
for stage in $stages; do
  echo "== $stage $(date -u +%T)"
  case $stage in
    retarget) cmd="python3 benchmarks/bench_retarget.py --batch 64 1024 8192 --frames 621 --baseline-frames 100" ;;
    sim) cmd="python3 benchmarks/bench_sim.py --batch-sizes 1 64 512 2048 8192 --steps 60 --c-episodes 4 --c-steps 120" ;;
    vae) cmd="python3 benchmarks/bench_vae.py --batch-sizes 256 4096 --hidden 256" ;;
    evaluate) cmd="python3 benchmarks/bench_evaluate.py --episodes 1024 --c-episodes 16 --pool-episodes 64 --paper --head latent" ;;
    # the policy's latency on the host's CPU (the real robot plans on a CPU)
    latency) cmd="env JAX_PLATFORMS=cpu python3 benchmarks/bench_policy_latency.py" ;;
    apriltag) cmd="python3 benchmarks/bench_apriltag.py --frames 60" ;;
    tiny) cmd="python3 -m dexjax.cli quickstart --scale tiny --out $out/tiny --eval.backend mjx" ;;
    *) echo "unknown stage $stage"; continue ;;
  esac
  echo "$cmd" > "$out/$stage.txt"
  timeout "${STAGE_TIMEOUT:-300}" $cmd >> "$out/$stage.txt" 2>&1
  echo "rc=$? $(date -u +%T)" >> "$out/$stage.txt"
  grep -v Warning "$out/$stage.txt" | tail -25
  line=$(grep '^{"bench"' "$out/$stage.txt" | tail -1)
  if [ -n "$line" ]; then echo "$line" >> "$out/results.jsonl"; else echo "($stage: no JSON line)"; fi
done
