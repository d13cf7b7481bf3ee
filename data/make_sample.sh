#!/usr/bin/env bash
# The bundled sample: one task (mug on coaster), two short Stray Scanner demos and the two
# object scans, made by the synthetic generator (deterministic, so every machine gets the same).
# The easy case (--realism none): through the phone model the automatic detector does not yet find
# the mug and the coaster in this sample without prompts.
set -euo pipefail
out=${1:-data/sample}
here="$(cd "$(dirname "$0")/.." && pwd)"
"$here/.venv/bin/spot-pipeline" synth mug-on-coaster --demos 2 --seed 0 --out "$out" \
    --fps 15 --duration 4 --scan-frames 60 --rgb-size 640x480 --depth-size 256x192 --realism none
