#!/usr/bin/env bash
# The prepared GPU check (issue 22; ≤ 10 minutes on one GPU): install with a CUDA torch, then
#   1. every objective at the paper's shape (16 × 200, every frame) for two timed steps, fp32 and bf16
#      where native: no error, steps/s and peak GPU memory (benchmarks/train_throughput.py --device);
#   2. CM-GEN and CMC for more steps: their steady steps/s;
#   3. one few-shot fit on the GPU (small-preset recipe): its seconds;
#   4. the loader at the paper batch (benchmarks/loader.py).
# Usage: bash benchmarks/gpu_check.sh [OUT_DIR]   (JSON records and a log land in OUT_DIR, default gpu_check/)
# On a machine without a GPU it stops at once with one line.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-gpu_check}
mkdir -p "$out"
if ! nvidia-smi -L > "$out/nvidia-smi.txt" 2>&1; then
  echo "gpu_check: no NVIDIA GPU answers nvidia-smi -L; nothing to check" >&2
  exit 2
fi
exec > >(tee "$out/log.txt") 2>&1
t0=$(date +%s)
make install || { echo "gpu_check: make install failed"; exit 1; }
PY=.venv/bin/python
$PY -c "import torch; assert torch.cuda.is_available(), 'CPU-only torch installed'; print(torch.__version__, torch.cuda.get_device_name(0))" || exit 1
echo "install: $(( $(date +%s) - t0 )) s"
# 1. Every objective, paper shape, two timed steps (one warm-up).
$PY benchmarks/train_throughput.py --device cuda --settings paper --variants optimized bf16 --steps 2 \
  --json "$out/paper_every_objective.json"
# 2. The scaling arm's objectives at the paper batch, 20 timed steps: steady steps/s.
$PY benchmarks/train_throughput.py --device cuda --settings paper --variants optimized --objectives gen cmc \
  --steps 20 --json "$out/paper_gen_cmc.json"
# 3. One few-shot fit on the GPU at the small preset's recipe (48 classes, 5 shots, 256-d features).
$PY - "$out/fewshot.json" <<'EOF'
import json, sys, time
import numpy as np
from cmtouch.evaluate.fewshot import FewShotConfig, FrozenTask, fewshot_frozen
rng = np.random.default_rng(0)
means = rng.normal(size=(48, 256)).astype(np.float32)
draw = lambda k: (means[np.repeat(np.arange(48), k)] + rng.normal(0, 2, (48 * k, 256))).astype(np.float32)
xtr, xte = draw(5), draw(10)
ytr, yte = np.repeat(np.arange(48), 5), np.repeat(np.arange(48), 10)
config = FewShotConfig(steps=300, lr=1e-3, batch_size=64, patience=3, device="cuda")
task = FrozenTask(xtr, ytr, xte, yte, 48, seed=0)
fewshot_frozen(task, config=config)  # warm-up
start = time.perf_counter()
result = fewshot_frozen(task, config=config)
seconds = time.perf_counter() - start
json.dump({"seconds": seconds, "accuracy": result.accuracy, "steps": result.steps}, open(sys.argv[1], "w"), indent=1)
print(f"few-shot fit on cuda: {seconds:.2f} s, accuracy {result.accuracy:.3f}")
EOF
# 4. The loader at the paper batch, from memory and from the frame cache.
$PY benchmarks/loader.py --steps 20 --json "$out/loader.json"
echo "gpu_check: done in $(( $(date +%s) - t0 )) s; records in $out/"
