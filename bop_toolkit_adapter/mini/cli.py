"""``bop-oneviewall make-mini``: the command line of the mini-split generator."""

from __future__ import annotations

import argparse
import sys
import time

from .constants import DATASET_NAME, HARD_DETECTIONS_NAME, N_TEST_IMAGES, N_TRAIN_IMAGES
from .generate import make_mini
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
        choices=sorted(LAYOUTS),
        help="write a mini-split in another BOP layout family instead (DIR/<dataset>/, detections/): "
        + "; ".join(f"{k}: '{v.dataset}'" for k, v in sorted(LAYOUTS.items()))
        + " (tless and itodd under the toolkit's names, for scoring it side by side; see mini/layouts.py)",
    )
    return p


def main(args) -> int:
    t0 = time.perf_counter()
    if getattr(args, "layout", None):
        res = make_layout(args.out, args.layout, args.seed)
        print(
            f"wrote {res.root} ({res.n_test_images} test images, {res.n_targets} targets) and {res.detections} "
            f"({res.n_detections} detections) in {time.perf_counter() - t0:.1f} s; use --bop-path {res.bop_path} "
            f"--dataset {LAYOUTS[args.layout].dataset}",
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
