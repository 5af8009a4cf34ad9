"""Shared by the engine tests: the mini-split run command and the CSV rows to compare across runs."""

from __future__ import annotations

from pathlib import Path


def run_args(mini, out: Path, n_images: int, *extra: str) -> list[str]:
    """``bop-oneviewall run`` arguments for a lightweight run over the first ``n_images`` mini-split images."""
    return [
        "run",
        "--dataset",
        "mini",
        "--bop-path",
        str(mini.bop_path),
        "--detections",
        str(mini.detections),
        "--references",
        "auto",
        "--mode",
        "lightweight",
        "--max-images",
        str(n_images),
        "--out",
        str(out),
        "--quiet",
        *extra,
    ]


def csv_rows(path) -> list[str]:
    """The CSV lines without the time column (the only one that may differ between runs)."""
    lines = Path(path).read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    return [ln.rsplit(",", 1)[0] for ln in lines[1:]]
