#!/usr/bin/env bash
# Records the bundled samples (LIBERO-90 tasks 7, 20 and 30, one rollout each of at most 120 steps;
# both cameras) with replay inputs, their faithfulness group, both cameras' spatial maps for both
# targets and the FiLM attribution, into a staging folder (never samples/ itself), and prints the
# sizes.
#
#   python/scripts/record_samples.sh STAGING_DIR                         # the untrained policy, seed 0
#   python/scripts/record_samples.sh STAGING_DIR --checkpoint P          # a trained policy (libero.train's
#                                                                         # checkpoint): its image size and
#                                                                         # --fast-render, as it was trained;
#                                                                         # then the untrained policy on task 20
#                                                                         # as the contrast (untrained-*.h5)
#   extra arguments go to python -m attnscope_recorder.libero.rollout (e.g. --steps 60)
#
# Env: ATTNSCOPE_LIBERO_PY (default $REPO/.venv-libero/bin/python: the LIBERO stack of
# docs/LIBERO.md); the checkout's package is used (PYTHONPATH), not an installed copy.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
OUT="${1:?usage: record_samples.sh STAGING_DIR [--checkpoint P] [rollout options]}"
shift
case "$(cd "$(dirname "$OUT")" 2>/dev/null && pwd)/$(basename "$OUT")" in
  "$REPO/samples"|"$REPO/samples/") echo "record_samples.sh: write to a staging folder, not samples/" >&2; exit 2 ;;
esac
PY="${ATTNSCOPE_LIBERO_PY:-$REPO/.venv-libero/bin/python}"
export PYTHONPATH="$REPO/python${PYTHONPATH:+:$PYTHONPATH}"
EXTRA=("$@")
for a in "$@"; do
  if [ "$a" = "--checkpoint" ]; then EXTRA+=(--fast-render); break; fi
done
COMMON=(--steps 120 --replay --spatial --film --faithfulness --out "$OUT" --threads 1 "${EXTRA[@]}")
mkdir -p "$OUT"
t0=$(date +%s)
nice -n 10 "$PY" -m attnscope_recorder.libero.rollout --tasks 7 20 30 --episodes 1 "${COMMON[@]}"
if [ "${#EXTRA[@]}" -gt 0 ] && printf '%s\n' "${EXTRA[@]}" | grep -qx -- --checkpoint; then
  # The contrast: the same task 20 start by the untrained policy (random init, seed 0).
  tmp="$OUT/untrained.tmp"
  mkdir -p "$tmp"
  nice -n 10 "$PY" -m attnscope_recorder.libero.rollout --tasks 20 --episodes 1 --steps 120 --replay --spatial \
    --film --faithfulness --out "$tmp" --threads 1
  for f in "$tmp"/*.h5; do mv "$f" "$OUT/untrained-$(basename "$f")"; done
  rmdir "$tmp"
fi
echo "record_samples.sh: $(( $(date +%s) - t0 )) s" >&2
ls -l "$OUT"/*.h5 >&2
total=$(du -cb "$OUT"/*.h5 | tail -1 | cut -f1)
echo "record_samples.sh: $(ls "$OUT"/*.h5 | wc -l) files, $((total / 1000000)) MB together (limit 40 MB)" >&2
[ "$total" -lt 40000000 ] || { echo "record_samples.sh: over 40 MB" >&2; exit 1; }
