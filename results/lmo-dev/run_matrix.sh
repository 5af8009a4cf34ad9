#!/usr/bin/env bash
# The LM-O dev accuracy matrix (see README.md here). Run from the repository root:
#   bash results/lmo-dev/run_matrix.sh [CONFIG ...]      (no argument: all configs, in order)
# Each config = one eval_driver call (run + BOP19 scoring + per-estimate errors + overlays) into
# results/lmo-dev/<config>/. Single-threaded torch and nice: the machine is shared.
set -euo pipefail
PY=${PY:-.venv/bin/python}
BOP=../shared/data/bop
DETS=$BOP/detections/sim-cnos_lmo-test.json
REAL=../shared/data/references/linemod_real
IMAGES10=3,102,224,368,494,615,750,808,909,1069      # every 10th dev image (72 targets, all 4 scene groups)
IMAGES5=3,224,494,750,909                            # every 20th (36 targets)
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

run() {  # name, then eval_driver arguments
  local name=$1; shift
  echo "== $name"
  nice -n 10 $PY -m bop_toolkit_adapter.eval_driver --dataset lmo --split test --bop-path $BOP \
    --method oneviewall --out results/lmo-dev/$name --errors-table --overlays 2 --quiet "$@"
}

config() {
  case $1 in
    real-lightweight)     run $1 --detections $DETS --references $REAL --mode lightweight --images $IMAGES10 ;;
    rendered-lightweight) run $1 --detections $DETS --references rendered --mode lightweight --images $IMAGES10 ;;
    mirror-on-lightweight)  run $1 --detections $DETS --references $REAL --mode lightweight --mirror-fusion on --images $IMAGES10 ;;
    mirror-off-lightweight) run $1 --detections $DETS --references $REAL --mode lightweight --mirror-fusion off --images $IMAGES10 ;;
    gt-masks-lightweight) run $1 --detections gt --references $REAL --mode lightweight --images $IMAGES10 ;;
    real-standard)        run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $IMAGES10 ;;
    rendered-standard)    run $1 --detections $DETS --references rendered --mode standard --upright-pruning on --images $IMAGES10 ;;
    modes5-lightweight)   run $1 --detections $DETS --references $REAL --mode lightweight --images $IMAGES5 ;;
    modes5-standard)      run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $IMAGES5 ;;
    modes5-full)          run $1 --detections $DETS --references $REAL --mode full --images $IMAGES5 ;;
    im3-sam6d)            run $1 --detections $BOP/detections/sam6d-ism_lmo-test_im3.json --references $REAL --mode standard --upright-pruning on --images 3 ;;
    im3-simcnos)          run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images 3 ;;
    *) echo "unknown config $1" >&2; exit 2 ;;
  esac
}

ALL="im3-sam6d im3-simcnos real-lightweight rendered-lightweight mirror-on-lightweight mirror-off-lightweight modes5-lightweight modes5-standard real-standard rendered-standard modes5-full gt-masks-lightweight"
for c in ${@:-$ALL}; do config $c; done
$PY results/lmo-dev/summarize.py
