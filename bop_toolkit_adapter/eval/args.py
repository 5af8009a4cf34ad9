"""The command-line inputs every scorer takes (``eval`` for BOP19, ``eval --task bop24``)."""

from __future__ import annotations

import argparse


def add_scoring_inputs(p: argparse.ArgumentParser, targets_default: str) -> argparse.ArgumentParser:
    """--dataset, --bop-path, --results, --out, --split, --targets (default ``targets_default``), --device."""
    p.add_argument("--dataset", required=True)
    p.add_argument("--bop-path", default=None, help="folder holding <dataset>/ (default: $BOP_PATH)")
    p.add_argument("--results", required=True, metavar="FILE.csv")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--split", default="test")
    p.add_argument(
        "--targets", default=targets_default, metavar="FILE", help="targets file name inside the dataset folder"
    )
    p.add_argument("--device", default=None, help="torch device (default cpu)")
    return p
