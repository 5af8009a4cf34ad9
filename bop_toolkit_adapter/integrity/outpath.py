"""``--out`` checked before any work: a run that cannot write its results must say so at once,
not after every image was computed."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from ..errors import BopInputError

#: the files a run writes beside ``<stem>.csv``
SIBLINGS = (".jsonl", ".lock", "_skips.json", "_skips.md", "_run.json")


def output_files(out_csv: str | os.PathLike) -> list[Path]:
    """The CSV and every file a run writes beside it."""
    out_csv = Path(out_csv)
    return [out_csv] + [out_csv.with_name(out_csv.stem + s) for s in SIBLINGS]


def check_output_path(out_csv: str | os.PathLike, dataset: str | None = None) -> Path:
    """Raise BopInputError when the run could not write ``out_csv`` (and its cache, lock and
    reports): a bad BOP file name (or one naming another dataset than ``dataset``: the scorer
    takes the dataset from the name), an existing directory of that name, a parent that is a
    file, a folder that cannot be created or written. Creates the folder. Returns the path."""
    from ..formats.submission import parse_result_filename

    if str(out_csv).endswith(os.sep) or Path(out_csv).name in ("", ".", ".."):
        raise BopInputError("--out must name a results file METHOD_DATASET-SPLIT.csv, not a folder", out_csv)
    out_csv = Path(out_csv)
    parts = parse_result_filename(out_csv)  # the name the CSV writer will insist on, checked now
    if dataset is not None and parts["dataset"] != dataset:
        raise BopInputError(
            f"--out names dataset '{parts['dataset']}' but the run is on '{dataset}'; the BOP scorer "
            f"reads the dataset from the file name (use e.g. oneviewall_{dataset}-test.csv)",
            out_csv,
        )
    for p in output_files(out_csv):
        if p.is_dir():
            raise BopInputError(
                "--out: this output path is an existing directory; name a .csv file "
                "(e.g. DIR/oneviewall_DATASET-test.csv)",
                p,
            )
    parent = out_csv.parent
    for anc in [parent, *parent.parents]:
        if anc.exists():
            if not anc.is_dir():
                raise BopInputError(f"--out: '{anc}' is a file, so nothing can be written under it", out_csv)
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BopInputError(f"--out: cannot create the output folder ({exc.strerror})", parent) from None
    try:  # a real write: os.access is wrong for root and for read-only mounts
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise BopInputError(f"--out: the output folder is not writable ({exc.strerror})", parent) from None
    for p in output_files(out_csv):
        if p.exists() and not os.access(p, os.R_OK):
            raise BopInputError("--out: an existing output file cannot be read", p)
    return out_csv
