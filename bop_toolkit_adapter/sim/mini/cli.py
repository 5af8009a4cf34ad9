"""``bop-oneviewall make-mini``: the command line of the mini-split generator."""

from __future__ import annotations

import argparse
import sys
import time

from ...errors import BopInputError
from .constants import DATASET_NAME, HARD_DETECTIONS_NAME, N_TEST_IMAGES, N_TRAIN_IMAGES
from .generate import make_mini
from .h3 import H3_DATASET_NAME, make_mini_h3
from .layouts import LAYOUTS, make_layout


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "make-mini",
        help="write the deterministic mini BOP dataset (test data on a fresh machine)",
        description="Write DIR/mini/ (a complete BOP dataset 'mini': 4 coloured objects, one with a continuous "
        "and one with a discrete symmetry, a test and a train scene with noisy depth, masks, GT info, "
        "targets) and DIR/detections/sim-cnos_mini-test.json (simulated CNOS detections). "
        "The same seed gives byte-identical files on one machine (across CPUs, equal within float rounding).",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (it will hold mini/ and detections/)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--n-test", type=int, default=N_TEST_IMAGES, help=f"test images (default {N_TEST_IMAGES})")
    p.add_argument(
        "--n-train", type=int, default=N_TRAIN_IMAGES, help=f"train (reference) images (default {N_TRAIN_IMAGES})"
    )
    p.add_argument(
        "--hard-detections",
        action="store_true",
        help=f"also write DIR/detections/{HARD_DETECTIONS_NAME} (harder CNOS-like detections: larger mask "
        "errors, partial masks, more misses, false positives that outscore the truth); the other "
        "files are the same with and without it",
    )
    p.add_argument(
        "--layout",
        default=None,
        choices=[*sorted(LAYOUTS), "h3"],
        help="write a mini-split in another BOP layout family instead (DIR/<dataset>/, detections/): "
        + "; ".join(f"{k}: '{v.dataset}'" for k, v in sorted(LAYOUTS.items()))
        + f"; h3: '{H3_DATASET_NAME}' (BOP-H3 model-free: onboarding_static/ instead of train/). tless, itodd, "
        "ycbv and hb are named as the toolkit's datasets, to score them side by side (mini/layouts.py). Each "
        "layout has its own image counts: --n-test, --n-train and --hard-detections do not apply",
    )
    return p


def main(args) -> int:
    t0 = time.perf_counter()
    layout = getattr(args, "layout", None)
    if layout:
        if getattr(args, "hard_detections", False):
            raise BopInputError("make-mini: --hard-detections is for the 'mini' split only, not with --layout")
        if layout == "h3":
            res, name = make_mini_h3(args.out, args.seed), H3_DATASET_NAME
        else:
            res, name = make_layout(args.out, layout, args.seed), LAYOUTS[layout].dataset
        print(
            f"wrote {res.root} ({res.n_test_images} test images, {res.n_targets} targets) and {res.detections} "
            f"({res.n_detections} detections) in {time.perf_counter() - t0:.1f} s; use --bop-path {res.bop_path} "
            f"--dataset {name}",
            file=sys.stderr,
        )
        return 0
    res = make_mini(
        args.out,
        args.seed,
        n_test=args.n_test,
        n_train=args.n_train,
        hard_detections=bool(getattr(args, "hard_detections", False)),
    )
    hard = f" and {res.hard_detections}" if res.hard_detections is not None else ""
    print(
        f"wrote {res.root} ({res.n_test_images} test images, {res.n_targets} targets) and {res.detections} "
        f"({res.n_detections} detections){hard} in {time.perf_counter() - t0:.1f} s; use --bop-path {res.bop_path} "
        f"--dataset {DATASET_NAME}",
        file=sys.stderr,
    )
    return 0
