#!/usr/bin/env bash
# The GPU benchmark for a session lent an accelerator (the device tool): every preset pair and
# the default preset at the four sizes, fp32 then bf16 and fp16 autocast, CUDA max-allocated
# memory. About 5 minutes on one H100. Results come back under $OUT/bench-<precision>/.
# Usage there: bash scripts/device_bench.sh   (PRECISIONS="fp16" to run fewer)
set -euo pipefail
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
for precision in ${PRECISIONS:-fp32 bf16 fp16}; do
  python3 -m casstereo_core.cli bench --device cuda --precision "$precision" \
    --sizes 640x480,960x512,1280x720,1920x1080 \
    --methods gwcnet_cas,gwcnet,psmnet_cas,psmnet,light_cas \
    --warmup 3 --repeats 10 --accuracy-pairs 8 --out "$OUT/bench-$precision"
done
