#!/usr/bin/env bash
# The commit issue 14 was measured on (cc2d3d7), run with its own code on HELDOUT20, default settings,
# K = 3, into results/lmo-dev/masks-issue-<mode>-<src>-held20/ (masks_table.py's "issue" rows):
#   bash results/lmo-dev/issue_baseline.sh [standard|lightweight ...]
# cc2d3d7 is checked out as a detached git worktree under work_dirs/ (nothing else is touched).
set -euo pipefail
REPO=$(cd "$(dirname "$0")/../.." && pwd)
cd "$REPO"
PY=${PY:-$REPO/.venv/bin/python}
BASE=work_dirs/base-cc2d3d7
[ -d $BASE ] || git worktree add -q --detach $BASE cc2d3d7
HELDOUT20=39,79,126,207,263,342,425,476,529,589,652,736,762,794,840,902,956,1038,1107,1176
SHARED=$(cd "$REPO/../shared" && pwd)
for mode in ${@:-standard lightweight}; do
  for src in hard1 seg sim; do
    case $src in
      hard1) D=$REPO/work_dirs/hard-cnos-seed1_lmo-test.json ;;
      seg) D=$REPO/work_dirs/seg-grabcut_lmo-test.json ;;
      sim) D=$SHARED/data/bop/detections/sim-cnos_lmo-test.json ;;
    esac
    [ -f "$D" ] || { echo "missing $D: run results/lmo-dev/run_matrix.sh's masks configs first (they make it)" >&2; exit 2; }
    out=$REPO/results/lmo-dev/masks-issue-$mode-$src-held20
    rm -rf "$out"
    echo "== ${out##*/} $(date -u +%H:%M:%S)"
    (cd $BASE && PYTHONPATH=$PWD $PY -m bop_toolkit_adapter.eval_driver --dataset lmo --split test \
      --bop-path $SHARED/data/bop --method oneviewall --out "$out" --overlays 0 --quiet --no-resume \
      --workers "${WORKERS:-$(nproc)}" --detections "$D" --references $SHARED/data/references/linemod_real \
      --mode $mode --images $HELDOUT20)
  done
done
