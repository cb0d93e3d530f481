#!/usr/bin/env bash
# The evaluation set of the trained policy: per task, episodes from LIBERO init states that no
# demonstration started from (the demonstrations come from fresh placements; init states 20-29 by
# default, apart from the 0-19 the checkpoint's success was measured on), each recorded with replay
# inputs, both cameras' spatial maps and FiLM attribution (libero.rollout --replay --spatial --film,
# rendered as the policy was trained: --fast-render), then evaluated for faithfulness through its
# public entry point (python -m attnscope_recorder.faithfulness FILE --policy baku-arch --checkpoint P),
# so a change to that evaluation is picked up by a rerun with ATTNSCOPE_REDO_FAITHFULNESS=1.
#
#   python/scripts/record_eval_set.sh DIR                       # the committed checkpoint, tasks 7 20 30,
#                                                               # init states 20-29, <= 200 steps
#   python/scripts/record_eval_set.sh DIR --checkpoint P --tasks "7 20" --inits 20-24 --steps 160
#
# Resumable per episode: an episode whose file is in DIR is not recorded again (the recorder writes
# through a .part file: a killed rollout leaves no file, and its scratch folder is cleared on the
# next run), a file without a /faithfulness group gets it (the evaluation replaces the file in one
# rename). DIR/timings.tsv gets one line per step done (task, init, what, seconds), so the set's
# seconds on a machine add up over sittings; DIR/manifest.json lists every episode (task, init,
# outcome, steps, seconds) at the end.
#
# Env: ATTNSCOPE_LIBERO_PY (default $REPO/.venv-baku/bin/python, else $REPO/.venv-libero/bin/python:
# the LIBERO stack of python/README.md); ATTNSCOPE_REDO_FAITHFULNESS=1 evaluates every file again;
# ATTNSCOPE_NICE (default 10); ATTNSCOPE_FAITH_STEPS=N evaluates about N evenly spaced steps an episode
# (faithfulness --every ceil(T/N), T the episode's steps; default: every step); ATTNSCOPE_FAITH_ARGS adds
# arguments to the evaluation (split on spaces, e.g. "--sanity-steps 2"). The checkout's package is used
# (PYTHONPATH), not an installed copy.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
usage="usage: record_eval_set.sh DIR [--checkpoint P] [--tasks \"7 20 30\"] [--inits A-B] [--steps N]"
OUT="${1:?$usage}"
shift
CKPT="$REPO/python/checkpoints/baku_arch_libero90_scripted_t07_t20_t30_64px.pt"
TASKS="7 20 30"
INITS="20-29"
STEPS=200
while [ $# -gt 0 ]; do
  case "$1" in
    --checkpoint) CKPT="$2"; shift 2 ;;
    --tasks) TASKS="$2"; shift 2 ;;
    --inits) INITS="$2"; shift 2 ;;
    --steps) STEPS="$2"; shift 2 ;;
    *) echo "record_eval_set.sh: unknown argument $1; $usage" >&2; exit 2 ;;
  esac
done
case "$INITS" in
  *-*) I0="${INITS%-*}"; I1="${INITS#*-}" ;;
  *) I0="$INITS"; I1="$INITS" ;;
esac
[[ "$I0" =~ ^[0-9]+$ && "$I1" =~ ^[0-9]+$ && "$I0" -le "$I1" ]] || { echo "record_eval_set.sh: --inits A-B, got $INITS" >&2; exit 2; }
[[ "$STEPS" =~ ^[0-9]+$ ]] || { echo "record_eval_set.sh: --steps N, got $STEPS" >&2; exit 2; }
[ -f "$CKPT" ] || { echo "record_eval_set.sh: no checkpoint at $CKPT" >&2; exit 2; }
CKPT="$(cd "$(dirname "$CKPT")" && pwd)/$(basename "$CKPT")"
PY="${ATTNSCOPE_LIBERO_PY:-}"
if [ -z "$PY" ]; then
  PY="$REPO/.venv-baku/bin/python"
  [ -x "$PY" ] || PY="$REPO/.venv-libero/bin/python"
fi
[ -x "$PY" ] || { echo "record_eval_set.sh: no LIBERO python at $PY (set ATTNSCOPE_LIBERO_PY)" >&2; exit 2; }
export PYTHONPATH="$REPO/python${PYTHONPATH:+:$PYTHONPATH}"
NICE="${ATTNSCOPE_NICE:-10}"
FAITH_STEPS="${ATTNSCOPE_FAITH_STEPS:-}"
[ -z "$FAITH_STEPS" ] || [[ "$FAITH_STEPS" =~ ^[1-9][0-9]*$ ]] || { echo "record_eval_set.sh: ATTNSCOPE_FAITH_STEPS=N (N >= 1), got $FAITH_STEPS" >&2; exit 2; }
read -r -a FAITH_ARGS <<< "${ATTNSCOPE_FAITH_ARGS:-}"
mkdir -p "$OUT"
TIMINGS="$OUT/timings.tsv"
[ -f "$TIMINGS" ] || printf 'task\tinit\twhat\tseconds\n' > "$TIMINGS"

has_faithfulness() {
  "$PY" -c 'import sys, h5py; f = h5py.File(sys.argv[1], "r"); sys.exit(0 if "faithfulness" in f else 1)' "$1"
}

t_all=$(date +%s)
for i in $(seq "$I0" "$I1"); do          # init states outermost: a partial set covers every task
  for t in $TASKS; do
    tt=$(printf '%02d' "$t")
    shopt -s nullglob
    have=("$OUT"/libero_90-task"$tt"-*-init"$i".h5)
    shopt -u nullglob
    if [ "${#have[@]}" -eq 0 ]; then
      tmp="$OUT/.rec-task$tt-init$i"
      rm -rf "$tmp"
      mkdir -p "$tmp"
      echo "record_eval_set.sh: task $t init $i: recording" >&2
      t0=$(date +%s)
      nice -n "$NICE" "$PY" -m attnscope_recorder.libero.rollout --tasks "$t" --episodes 1 --init "$i" \
        --steps "$STEPS" --checkpoint "$CKPT" --fast-render --replay --spatial --film --threads 1 --out "$tmp" >&2
      src=("$tmp"/*.h5)
      [ "${#src[@]}" -eq 1 ] && [ -f "${src[0]}" ] || { echo "record_eval_set.sh: task $t init $i: no file written" >&2; exit 1; }
      base="$(basename "${src[0]}" .h5)"
      dst="$OUT/${base%-ep0}-init$i.h5"
      mv "${src[0]}" "$dst"
      rmdir "$tmp"
      printf '%s\t%s\trecord\t%s\n' "$t" "$i" "$(( $(date +%s) - t0 ))" >> "$TIMINGS"
      have=("$dst")
    fi
    f="${have[0]}"
    if [ "${ATTNSCOPE_REDO_FAITHFULNESS:-0}" = 1 ] || ! has_faithfulness "$f"; then
      every=()
      if [ -n "$FAITH_STEPS" ]; then
        n=$("$PY" -c 'import sys, h5py; print(h5py.File(sys.argv[1], "r")["steps/attn/self"].shape[0])' "$f")
        every=(--every "$(( (n + FAITH_STEPS - 1) / FAITH_STEPS ))")
      fi
      echo "record_eval_set.sh: task $t init $i: faithfulness ${every[*]} ${FAITH_ARGS[*]}" >&2
      t0=$(date +%s)
      nice -n "$NICE" "$PY" -m attnscope_recorder.faithfulness "$f" --policy baku-arch --checkpoint "$CKPT" --seed 0 \
        "${every[@]}" "${FAITH_ARGS[@]}" >&2
      printf '%s\t%s\tfaithfulness\t%s\n' "$t" "$i" "$(( $(date +%s) - t0 ))" >> "$TIMINGS"
    fi
  done
done
"$PY" - "$OUT" "$CKPT" <<'PY'
import glob, json, os, sys
import h5py
import numpy as np
out, ckpt = sys.argv[1], sys.argv[2]
secs = {}
with open(os.path.join(out, "timings.tsv")) as fh:
    next(fh)
    for line in fh:
        t, i, what, s = line.rstrip("\n").split("\t")
        secs.setdefault((int(t), int(i)), {}).setdefault(what, 0)
        secs[(int(t), int(i))][what] += int(s)
rows = []
for p in sorted(glob.glob(os.path.join(out, "*.h5"))):
    with h5py.File(p, "r") as f:
        m = f["meta"].attrs
        t, i = int(m["task_id"]), int(m["init_state"])
        rows.append({"file": os.path.basename(p), "task": t, "task_name": str(m["task_name"]), "init": i,
                     "success": bool(np.asarray(f["steps/success"]).any()), "steps": int(f["steps/action"].shape[0]),
                     "faithfulness": "faithfulness" in f, "bytes": os.path.getsize(p),
                     "seconds": secs.get((t, i), {})})
total = {w: sum(r["seconds"].get(w, 0) for r in rows) for w in ("record", "faithfulness")}
man = {"checkpoint": os.path.basename(ckpt), "episodes": rows, "seconds": total}
with open(os.path.join(out, "manifest.json.tmp"), "w") as fh:
    json.dump(man, fh, indent=1)
os.replace(os.path.join(out, "manifest.json.tmp"), os.path.join(out, "manifest.json"))
by = {}
for r in rows:
    by.setdefault(r["task"], []).append(r)
for t in sorted(by):
    s = by[t]
    print(f"task {t}: {sum(r['success'] for r in s)}/{len(s)} successes, init states "
          f"{', '.join(str(r['init']) + ('S' if r['success'] else 'F') for r in s)}", file=sys.stderr)
print(f"{len(rows)} episodes, {sum(r['bytes'] for r in rows) / 1e6:.1f} MB; seconds on this machine (all sittings): "
      f"recording {total['record']}, faithfulness {total['faithfulness']}, together {sum(total.values())}",
      file=sys.stderr)
PY
echo "record_eval_set.sh: this sitting $(( $(date +%s) - t_all )) s" >&2
