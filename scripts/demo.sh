#!/usr/bin/env bash
# `make demo`: make the sample data on first use, then run the pipeline over it.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
SAMPLE=data/sample
if [ ! -f "$SAMPLE/spot.yaml" ]; then
    echo "generating the sample data into $SAMPLE (once)"
    bash data/make_sample.sh "$SAMPLE"
fi
"$BIN/spot-pipeline" stages
"$BIN/spot-pipeline" run "$SAMPLE"
"$BIN/spot-pipeline" status "$SAMPLE"
echo
echo "outputs:   $SAMPLE/spot-out/"
echo "inspect:   $BIN/spot-pipeline inspect $SAMPLE --save sample.rrd   (then: rerun sample.rrd)"
