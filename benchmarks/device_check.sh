#!/usr/bin/env bash
# The accelerator figures in one prepared run, for a session lent a GPU machine (issue 4's H100
# target: CVML-18, 128 px, batch 128, bfloat16, >= 30 % of the chip's bf16 peak).
#
# That machine's image already holds jax with CUDA, flax, optax, orbax, scipy, scikit-learn,
# opencv, matplotlib and tqdm, and nothing here renders, so no wheels need to travel; the
# project runs from the working tree (PYTHONPATH), not installed. Through the device tool:
#     run(command="bash benchmarks/device_check.sh", timeout_s=600)
# Everything it prints also lands in $OUT (or /tmp/device_check): device_check.log and one JSON
# per benchmark. Steps run in order of importance, each under its own timeout, and a step that
# would end past BUDGET_S (default 540 s, inside the tool's 600 s) is skipped, so a slow compile
# costs the later figures, never the whole call. Runs on a CPU too (BUDGET_S=... to try it).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-/tmp/device_check}"
mkdir -p "$OUT"
exec > >(tee "$OUT/device_check.log") 2>&1
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY="${PYTHON:-python3}"
BUDGET_S="${BUDGET_S:-540}"

# step NAME TIMEOUT_S COMMAND...: run unless it could end past the budget
step() {
    local name="$1" limit="$2"
    shift 2
    if (( SECONDS + limit > BUDGET_S )); then
        echo "== $name: skipped (${SECONDS}s used, needs up to ${limit}s of ${BUDGET_S}s)"
        return
    fi
    echo "== $name (${SECONDS}s used, timeout ${limit}s): $*"
    timeout "$limit" "$@"
    echo "== $name: exit $? at ${SECONDS}s"
}

nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv 2>/dev/null \
    || echo "nvidia-smi: not found"
"$PY" -c 'import jax, flax, optax, orbax.checkpoint as ocp, numpy as np
print("python", __import__("sys").version.split()[0], "jax", jax.__version__, "flax", flax.__version__,
      "optax", optax.__version__, "orbax", ocp.__version__ if hasattr(ocp, "__version__") else "?",
      "numpy", np.__version__)
print("devices", jax.devices())'

# a tiny step first: a version mismatch shows here in seconds, not after a long compile
step smoke 120 "$PY" benchmarks/train_step.py --archs resnet18 --size 64 --width 0.25 --batch 16 \
    --no-demo --warmup 1 --steps 2
step "CVML-18 bf16 b128 (the target)" 240 "$PY" benchmarks/train_step.py --dtype bfloat16 \
    --archs resnet18 --batch 128 --no-demo --warmup 3 --steps 10 --json "$OUT/train_bf16_resnet18.json"
step "where the CVML-18 bf16 step spends its time" 120 "$PY" benchmarks/profile_step.py --dtype bfloat16 \
    --arch resnet18 --batch 128 --top 30
step "other nets bf16 b128 and the demo preset" 200 "$PY" benchmarks/train_step.py --dtype bfloat16 \
    --archs base,aae,resnet34 --batch 128 --warmup 3 --steps 10 --json "$OUT/train_bf16_others.json"
step "CVML-18 float32 b128" 120 "$PY" benchmarks/train_step.py --archs resnet18 --batch 128 --no-demo \
    --warmup 3 --steps 10 --json "$OUT/train_f32_resnet18.json"
step "predictor latency" 90 "$PY" benchmarks/predict.py --archs base,resnet18 --repeats 30 \
    --json "$OUT/predict.json"
# lax's convolutions (the GPU path) against the tests' tolerances: full float32 precision, as
# XLA's default uses TF32 on these GPUs (tests/conftest.py pins JAX_PLATFORMS only if unset)
step "model, loss and training tests on the GPU" 150 env JAX_PLATFORMS=cuda JAX_DEFAULT_MATMUL_PRECISION=highest \
    "$PY" -m pytest -q -x -p no:cacheprovider tests/test_models.py tests/test_losses.py tests/test_augment.py \
    tests/test_train.py
echo "== done in ${SECONDS}s"
