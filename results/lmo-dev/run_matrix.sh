#!/usr/bin/env bash
# The LM-O dev accuracy matrix (README.md here is generated from its outputs by summarize.py).
# Run from the repository root:
#   bash results/lmo-dev/run_matrix.sh [CONFIG ...]      (no argument: every config, in order)
# Each config = one eval_driver call (run + BOP19 scoring + per-estimate errors + 2 overlays) into
# results/lmo-dev/<config>/. "*-on20" / "*-on10" configs re-score an existing CSV on an image subset
# (no new run). One torch thread per worker, WORKERS processes (default: all cores). Each config's
# folder is made anew; only real-standard keeps two overlays (the figures in git stay small).
# Run by `make results` (results/make_results.py), which refuses a dirty tree.
set -euo pipefail
PY=${PY:-.venv/bin/python}
BOP=../shared/data/bop
DETS=$BOP/detections/sim-cnos_lmo-test.json
HARD=work_dirs/hard-cnos_lmo-test.json    # harder CNOS-like detections, generated (deterministic, seed 0)
REAL=../shared/data/references/linemod_real
IMAGES10=3,102,224,368,494,615,750,808,909,1069      # every 10th dev image (72 targets, all 4 scene groups)
IMAGES20=3,61,102,162,224,283,368,438,494,543,615,691,750,770,808,867,909,972,1069,1144  # every 5th dev image
# 20 other dev images (none of IMAGES20, on which the score combination was chosen): the held-out check
HELDOUT20=39,79,126,207,263,342,425,476,529,589,652,736,762,794,840,902,956,1038,1107,1176
HARD1=work_dirs/hard-cnos-seed1_lmo-test.json  # hard-cnos drawn again (seed 1)
SEG=work_dirs/seg-grabcut_lmo-test.json    # GrabCut of the real RGB from noisy GT boxes (detection_seg.py, seed 0)
# the selection study (selection.md): the evidence weights were fitted on sel-choice-* (IMAGES20 hard-cnos,
# IMAGES10 sim-cnos); HELDOUT20 reports them, with hard-cnos seed 1, seg-grabcut and sim-cnos (selection.md ran it
# as its two halves, HELDOUT10 = every other image and HELDOUT10B, and pools them)
WORKERS=${WORKERS:-$(nproc)}
# the K = 3 runs that exponent_sweep.py re-scores from their caches estimate every one of the K
# detections (--prune-detections off): pruning is exact for the default formula only
D=results/lmo-dev

run() {  # name, then eval_driver arguments
  local name=$1; shift
  local overlays=0
  [ "$name" = real-standard ] && overlays=2
  echo "== $name $(date -u +%H:%M:%S)"
  rm -rf "${D:?}/$name"
  $PY -m bop_toolkit_adapter.eval.driver --dataset lmo --split test --bop-path $BOP \
    --method oneviewall --out $D/$name --errors-table --overlays $overlays --quiet --no-resume \
    --workers "$WORKERS" "$@"
}

hard() {  # the hard-cnos detections of the LM-O split (made once; a few seconds)
  [ -f $HARD ] || $PY -m bop_toolkit_adapter.sim.detection_sim --dataset lmo --bop-path $BOP --out $HARD --seed 0
}

hard1() {
  [ -f $HARD1 ] || $PY -m bop_toolkit_adapter.sim.detection_sim --dataset lmo --bop-path $BOP --out $HARD1 --seed 1
}

seg() {  # the seg-grabcut detections of the images the selection study runs (GrabCut: minutes)
  [ -f $SEG ] || $PY -m bop_toolkit_adapter.sim.detection_seg --dataset lmo --bop-path $BOP --out $SEG --seed 0 --images $IMAGES20,$HELDOUT20
}

config() {
  case $1 in
    im3-sam6d)              run $1 --detections $BOP/detections/sam6d-ism_lmo-test_im3.json --references $REAL --mode standard --upright-pruning on --images 3 ;;
    im3-simcnos)            run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images 3 ;;
    real-standard)          run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on ;;
    rendered-standard)      run $1 --detections $DETS --references rendered --mode standard --upright-pruning on ;;
    rendered-standard-on20) run $1 --detections $DETS --references rendered --mode standard --upright-pruning on --images $IMAGES20 ;;
    real-standard-on20)     run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $IMAGES20 --prune-detections off ;;
    real-lightweight)       run $1 --detections $DETS --references $REAL --mode lightweight ;;
    mirror-on-lightweight-on20)  run $1 --detections $DETS --references $REAL --mode lightweight --mirror-fusion on --images $IMAGES20 ;;
    mirror-off-lightweight-on20) run $1 --detections $DETS --references $REAL --mode lightweight --mirror-fusion off --images $IMAGES20 ;;
    rendered-lightweight-on20)   run $1 --detections $DETS --references rendered --mode lightweight --images $IMAGES20 ;;
    modes-on10-lightweight) run $1 --detections $DETS --references $REAL --mode lightweight --images $IMAGES10 ;;
    modes-on10-standard)    run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $IMAGES10 ;;
    full-on10)              run $1 --detections $DETS --references $REAL --mode full --images $IMAGES10 ;;
    bopframe-lightweight-on10) run $1 --detections $DETS --references auto:test --mode lightweight --images $IMAGES10 ;;
    standard-on20)          run $1 --detections $DETS --results $D/real-standard/oneviewall_lmo-test.csv --images $IMAGES20 ;;
    standard-on10)          run $1 --detections $DETS --results $D/real-standard/oneviewall_lmo-test.csv --images $IMAGES10 ;;
    lightweight-on20)       run $1 --detections $DETS --results $D/real-lightweight/oneviewall_lmo-test.csv --images $IMAGES20 ;;
    lightweight-on10)       run $1 --detections $DETS --results $D/real-lightweight/oneviewall_lmo-test.csv --images $IMAGES10 ;;
    gt-masks-lightweight)   run $1 --detections gt --references $REAL --mode lightweight ;;
    sim-k1-standard-on20)   run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $IMAGES20 --detections-per-object 1 ;;
    hard-standard-on20)     hard; run $1 --detections $HARD --references $REAL --mode standard --upright-pruning on --images $IMAGES20 --prune-detections off ;;
    hard-k1-standard-on20)  hard; run $1 --detections $HARD --references $REAL --mode standard --upright-pruning on --images $IMAGES20 --detections-per-object 1 ;;
    task-detection-sim-on20)  run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $IMAGES20 --task detection ;;
    task-detection-hard-on20) hard; run $1 --detections $HARD --references $REAL --mode standard --upright-pruning on --images $IMAGES20 --task detection ;;
    heldout-hard1-k1)       hard1; run $1 --detections $HARD1 --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --detections-per-object 1 ;;
    heldout-hard1)          hard1; run $1 --detections $HARD1 --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --prune-detections off ;;
    # the selection study (selection.md): K = 3 caches of every detection (prune off) to fit / re-score the
    # evidence weights, and the held-out runs with --selection geometric (the score before) and evidence (the default)
    sel-choice-hard-on20)   hard; run $1 --detections $HARD --references $REAL --mode standard --upright-pruning on --images $IMAGES20 --prune-detections off ;;
    sel-choice-sim-on10)    run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $IMAGES10 --prune-detections off ;;
    sel-geometric-standard-hard1-held20)     hard1; run $1 --detections $HARD1 --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --prune-detections off --selection geometric ;;
    sel-geometric-standard-seg-held20)       seg; run $1 --detections $SEG --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --prune-detections off --selection geometric ;;
    sel-geometric-standard-sim-held20)       run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --prune-detections off --selection geometric ;;
    sel-geometric-lightweight-hard1-held20)  hard1; run $1 --detections $HARD1 --references $REAL --mode lightweight --images $HELDOUT20 --prune-detections off --selection geometric ;;
    sel-geometric-lightweight-seg-held20)    seg; run $1 --detections $SEG --references $REAL --mode lightweight --images $HELDOUT20 --prune-detections off --selection geometric ;;
    sel-geometric-lightweight-sim-held20)    run $1 --detections $DETS --references $REAL --mode lightweight --images $HELDOUT20 --prune-detections off --selection geometric ;;
    sel-evidence-standard-hard1-held20)      hard1; run $1 --detections $HARD1 --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --selection evidence ;;
    sel-evidence-standard-seg-held20)        seg; run $1 --detections $SEG --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --selection evidence ;;
    sel-evidence-standard-sim-held20)        run $1 --detections $DETS --references $REAL --mode standard --upright-pruning on --images $HELDOUT20 --selection evidence ;;
    sel-evidence-lightweight-hard1-held20)   hard1; run $1 --detections $HARD1 --references $REAL --mode lightweight --images $HELDOUT20 --selection evidence ;;
    sel-evidence-lightweight-seg-held20)     seg; run $1 --detections $SEG --references $REAL --mode lightweight --images $HELDOUT20 --selection evidence ;;
    sel-evidence-lightweight-sim-held20)     run $1 --detections $DETS --references $REAL --mode lightweight --images $HELDOUT20 --selection evidence ;;
    # the mask-repair study (masks.md): chosen on IMAGES20, reported on HELDOUT20 with default settings
    masks-before-standard-*-held20|masks-before-lightweight-*-held20|masks-after-standard-*-held20|masks-after-lightweight-*-held20|masks-noplane-standard-*-held20|masks-noplane-lightweight-*-held20)
      local tag=${1#masks-}; local when=${tag%%-*}; tag=${tag#*-}; local mode=${tag%%-*}; local src=${tag#*-}; src=${src%-held20}
      local det=$DETS; [ "$src" = hard1 ] && { hard1; det=$HARD1; }; [ "$src" = seg ] && { seg; det=$SEG; }
      local before=()
      [ "$when" = before ] && before=(--set mask_refit=False --set mask_gate_frac=0 --set mask_plane_cut=False)
      [ "$when" = noplane ] && before=(--set mask_plane_cut=False)  # the defaults without the support-plane cut
      run $1 --detections $det --references $REAL --mode $mode --images $HELDOUT20 "${before[@]}" ;;
    masks-k1-standard-*-held20|masks-k1-lightweight-*-held20)  # the defaults with one detection per object (K = 1)
      local tag=${1#masks-k1-}; local mode=${tag%%-*}; local src=${tag#*-}; src=${src%-held20}
      local det=$DETS; [ "$src" = hard1 ] && { hard1; det=$HARD1; }; [ "$src" = seg ] && { seg; det=$SEG; }
      run $1 --detections $det --references $REAL --mode $mode --images $HELDOUT20 --detections-per-object 1 ;;
    *) echo "unknown config $1" >&2; exit 2 ;;
  esac
}

ALL="im3-sam6d im3-simcnos real-standard rendered-standard real-lightweight real-standard-on20 rendered-standard-on20 rendered-lightweight-on20 mirror-on-lightweight-on20 mirror-off-lightweight-on20 modes-on10-lightweight modes-on10-standard full-on10 bopframe-lightweight-on10 standard-on20 standard-on10 lightweight-on20 lightweight-on10 gt-masks-lightweight sim-k1-standard-on20 hard-standard-on20 hard-k1-standard-on20 task-detection-sim-on20 task-detection-hard-on20 heldout-hard1-k1 heldout-hard1"
SEL="sel-choice-hard-on20 sel-choice-sim-on10"
for m in standard lightweight; do for src in hard1 seg sim; do SEL="$SEL sel-geometric-$m-$src-held20 sel-evidence-$m-$src-held20"; done; done
MASKS=""
for m in standard lightweight; do for src in hard1 seg sim; do MASKS="$MASKS masks-before-$m-$src-held20 masks-noplane-$m-$src-held20 masks-after-$m-$src-held20 masks-k1-$m-$src-held20"; done; done
ALL="$ALL $SEL $MASKS"
for c in ${@:-$ALL}; do config $c; done
masks_oracle() {  # best-of-K of the mask study's K = 3 runs (their CSVs' own estimates), for masks_table.py
  local dirs; dirs=$(for m in standard lightweight; do for src in hard1 seg sim; do c=$D/masks-after-$m-$src-held20; [ -f $c/targets_evaluated.json ] && echo $c; done; done)
  [ -z "$dirs" ] || $PY $D/oracle.py $dirs --json $D/masks_oracle.json --workers "$WORKERS"
}
[ -n "${NO_SUMMARY:-}" ] && { masks_oracle; $PY $D/masks_table.py; exit 0; }  # only these configs' table (no re-scoring of others)
$PY $D/summarize.py
masks_oracle
$PY $D/masks_table.py
$PY $D/exponent_sweep.py   # the K = 3 runs re-scored with other exponents (from their caches)
# best-of-K by the bundled scorer's own errors, of the K = 3 runs that are there
ORC=$(for c in hard-standard-on20 heldout-hard1 sel-choice-hard-on20 sel-geometric-standard-hard1-held20 sel-geometric-standard-seg-held20 sel-geometric-standard-sim-held20 sel-geometric-lightweight-hard1-held20 sel-geometric-lightweight-seg-held20 sel-geometric-lightweight-sim-held20; do [ -f $D/$c/targets_evaluated.json ] && echo $D/$c; done)
[ -z "$ORC" ] || $PY $D/oracle.py $ORC --json $D/oracle.json
