#!/usr/bin/env bash
# The bundled sample: one task (mug on coaster), two short Stray Scanner demos and the two
# object scans, made by the synthetic generator (deterministic, so every machine gets the same).
set -euo pipefail
out=${1:-data/sample}
here="$(cd "$(dirname "$0")/.." && pwd)"
"$here/.venv/bin/spot-pipeline" synth mug-on-coaster --demos 2 --seed 0 --out "$out" \
    --fps 15 --duration 4 --scan-frames 60 --rgb-size 640x480 --depth-size 256x192
