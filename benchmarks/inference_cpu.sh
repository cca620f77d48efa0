#!/usr/bin/env bash
# The CPU speed table of docs/inference.md: StereoMamba vs GwcNet-gc vs SGBM, batch 1.
# Full-size networks take tens of seconds per run on a 2-core CPU, hence few runs; on a GPU use
# the defaults (10 warm-up + 30 timed runs): drop --runs/--warmup and add --device cuda.
set -euo pipefail
export OMP_WAIT_POLICY=PASSIVE
out=${1:-benchmarks/results}
mkdir -p "$out"
stereomamba benchmark --model stereomamba --model gwcnet-gc --model sgbm \
  --size 512x960 --size 1024x1280 --runs "${RUNS:-3}" --warmup "${WARMUP:-1}" --device cpu \
  --json "$out/inference_cpu.json"
