#!/usr/bin/env bash
# The full protocol on the mixed build (issue 30 item 4): the release's 10 folds, up to 100 epochs,
# patience 10, every method (INSIGHT strong and weak, the four CP baselines and the trivial
# baselines), 3 seeds in distribution and under shift, one seed on combined and transfer.
#
#   nohup nice -n 19 bash bench/mixed_protocol.sh > /tmp/mixed_protocol.log 2>&1 &
#
# Resumable: every step is an `insight evaluate` that loads the folds it finished before (and an
# unfinished fold's training continues from its last written epoch), so rerunning this script after
# a kill goes on where it stopped; a finished step costs seconds. Shift and transfer score the fold
# models of in_distribution and combined (`--models-from`) instead of training again.
# Environment: BENCH (the build, default runs/bench-mixed), OUT (default docs/results/mixed),
# JOBS (folds in parallel, default 2), EXTRA (more `insight evaluate` options, e.g. "--epochs 2" for
# a smoke test on a small build; empty for the protocol).
set -euo pipefail
BENCH=${BENCH:-runs/bench-mixed}
OUT=${OUT:-docs/results/mixed}
JOBS=${JOBS:-2}
EXTRA=${EXTRA:-}
D=$BENCH/datasets
if [ ! -f "$BENCH/build.json" ]; then
  echo "no finished build at $BENCH (insight sim build --profile mixed --out $BENCH)" >&2
  exit 2
fi
# shellcheck disable=SC2086  # EXTRA is a list of options
run() { echo "== $(date -u +%FT%TZ) insight evaluate $*"; insight evaluate --splits release --jobs "$JOBS" $EXTRA "$@"; }
for seed in 1337 1338 1339; do
  suffix=$([ "$seed" = 1337 ] && echo "" || echo "_seed$seed")
  run --data "$D/in_distribution" --out "$OUT/in_distribution$suffix" --seed "$seed" --save-models
  run --data "$D/in_distribution" --test "$D/shift" --out "$OUT/shift$suffix" --seed "$seed" \
    --models-from "$OUT/in_distribution$suffix"
done
run --data "$D/in_distribution" --data "$D/shift" --out "$OUT/combined" --save-models
run --data "$D/in_distribution" --data "$D/shift" --test "$D/ood" --out "$OUT/transfer" \
  --models-from "$OUT/combined"
python bench/seed_spread.py --root "$OUT" --out "$OUT/seeds.md"
echo "== $(date -u +%FT%TZ) done"
