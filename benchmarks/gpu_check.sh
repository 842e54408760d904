#!/usr/bin/env bash
# The full configuration on one GPU in one command (planned for < 8 minutes on one H100; no test needs a GPU).
#
#   bash benchmarks/gpu_check.sh [MODELS_DIR]        default MODELS_DIR: ${TMPDIR:-/tmp}/anymole_gpu_models
#   ANYMOLE_GPU_CHECK_DRY=1 bash benchmarks/gpu_check.sh   the same steps on the CPU with tiny models (dry run)
#
# 1. writes full-size random weights (pruned fp16 DynamiCrafter + ComfyUI CLIP files + both backbones,
#    10 GB; ANYMOLE_GPU_CHECK_CKPT=1 also writes and rehearses the 10.4 GB model.ckpt layout);
# 2. ICAdapt memory at the paper's settings (320x512, 16 clips per step in micro-batches of 4 or 2, bf16
#    autocast, checkpointing): two real optimisation steps per memory mode, peak CUDA memory each (beside
#    the CPU-derived account of benchmarks/results/icadapt_memory.json);
# 3. the rehearsal of workflows/anymole_full.json at the paper's resolution and task with few steps:
#    per-stage seconds, peak CUDA memory and the full pipeline's time extrapolated to the paper's steps.
# JSON results go to benchmarks/results/gpu_check_*.json (one line per stage is printed as it finishes).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python}"
MODELS="${1:-${TMPDIR:-/tmp}/anymole_gpu_models}"
export PYTHONUNBUFFERED=1

if [ -n "${ANYMOLE_GPU_CHECK_DRY:-}" ]; then
    echo "== dry run on the CPU (tiny models; checks every step's code path, measures nothing)"
    "$PY" -m benchmarks.full_weights "$MODELS" --list
    "$PY" -m benchmarks.icadapt_memory --step cpu --tiny --configs standard@2,lean-8bit@1 > /dev/null
    "$PY" -m benchmarks.rehearse_full --models "$MODELS" --layout pruned --profile gpu \
        --set "4.model=tiny (CPU smoke test, random weights)" --set "8.backbones=tiny (CPU, random backbones + image CNN)" \
        --set 3.height=64 --set 3.width=128 --set 4.height=64 --set 4.width=128 --set 8.batch=4 --set 5.micro_batch=2 \
        --set 5.batch_size=4 > /dev/null
    echo "dry run ok"
    exit 0
fi

"$PY" -c "import torch, sys; ok = torch.cuda.is_available(); print(torch.cuda.get_device_name(0) if ok else 'no CUDA device'); sys.exit(0 if ok else 1)"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
t0=$(date +%s)
layouts="pruned,clip,backbones"
[ -n "${ANYMOLE_GPU_CHECK_CKPT:-}" ] && layouts="ckpt,$layouts"
echo "== 1/3 full-size random weights -> $MODELS"
timeout 240 "$PY" -m benchmarks.full_weights "$MODELS" --layouts "$layouts"
echo "== 2/3 ICAdapt memory per mode at the paper's settings"
timeout 180 "$PY" -m benchmarks.icadapt_memory --step cuda --reuse benchmarks/results/icadapt_memory.json \
    --write gpu_check_icadapt_memory > /dev/null \
    || echo "ICAdapt memory check failed or timed out (see above)"
echo "== 3/3 rehearsal at 320x512, the paper's task, few steps"
timeout 300 "$PY" -m benchmarks.rehearse_full --models "$MODELS" --layout pruned --profile gpu \
    --threads "$(nproc)" --write gpu_check_rehearsal_pruned | grep -E '^\{"stage"|equivalent|"paper_settings_extrapolated_s"|"wall_s"'
if [ -n "${ANYMOLE_GPU_CHECK_CKPT:-}" ]; then
    timeout 300 "$PY" -m benchmarks.rehearse_full --models "$MODELS" --layout ckpt --profile gpu \
        --threads "$(nproc)" --write gpu_check_rehearsal_ckpt | grep -E '^\{"stage"|"paper_settings_extrapolated_s"|"wall_s"'
fi
echo "gpu check done in $(( $(date +%s) - t0 )) s; results: benchmarks/results/gpu_check_*.json"
