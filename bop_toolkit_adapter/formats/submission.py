"""BOP19 results CSV: writer, reader, validator, and the ``bop-oneviewall check`` command.

Format (https://bop.felk.cvut.cz/challenges/, docs/bop_challenge_2019.md of the toolkit)::

    scene_id,im_id,obj_id,score,R,t,time
    2,3,1,0.93,r11 r12 r13 r21 r22 r23 r31 r32 r33,tx ty tz,0.41

R: the row-major model-to-camera rotation (9 space-separated floats), t: translation in mm,
time: seconds for the whole image (the same on every row of one image). The file name is
``METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].csv`` where METHOD holds no '_'.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from bop_oneviewall.io import atomic_write_text  # noqa: F401  (re-exported for callers)

from ..errors import BopInputError

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
TIME_TOLERANCE_S = 1e-3  # the toolkit's per-image time consistency tolerance
ORTHONORMAL_TOL = 2e-2  # max |R^T R - I|; LM-O GT rotations themselves deviate by up to 0.009
TIME_DIGITS_NOTE = "every estimate of one image must carry the same time (within 1e-3 s)"


@dataclass
class Estimate:
    """One pose estimate: ``R`` (3, 3) model-to-camera, ``t`` (3,) in mm, ``time`` in s for the image."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0

    def __post_init__(self):
        self.scene_id, self.im_id, self.obj_id = int(self.scene_id), int(self.im_id), int(self.obj_id)
        self.score, self.time = float(self.score), float(self.time)
        self.R = np.asarray(_to_numpy(self.R), dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(_to_numpy(self.t), dtype=np.float64).reshape(3)


@dataclass(frozen=True)
class Problem:
    """One finding of :func:`validate_csv`. ``line`` is 1-based (None: the whole file)."""

    line: int | None
    message: str
    severity: str = "error"  # "error" (the toolkit would fail or mis-score) or "warning"
    field: str | None = None

    def format(self, path=None) -> str:
        where = f"{path}" if path is not None else ""
        if self.line is not None:
            where += f":{self.line}"
        prefix = f"{where}: " if where else ""
        fld = f" [{self.field}]" if self.field else ""
        return f"{prefix}{self.severity}{fld}: {self.message}"


def _to_numpy(x):
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return x


# ---------------------------------------------------------------------------------------------
# File names
# ---------------------------------------------------------------------------------------------

_NAME_RE = re.compile(
    r"^(?P<method>[^_]+)_(?P<dataset>[A-Za-z0-9]+)-(?P<split>[A-Za-z0-9]+)"
    r"(?:-(?P<split_type>[A-Za-z0-9]+))?(?:_(?P<id>[^_]+))?$"
)


def parse_result_filename(path) -> dict:
    """Split ``METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].csv`` into its parts.

    Returns {method, dataset, split, split_type (or None), id (or None)}; raises BopInputError naming
    the file when the name does not follow the pattern (METHOD must not contain '_')."""
    p = Path(path)
    if p.suffix != ".csv":
        raise BopInputError("results file name must end in .csv (METHOD_DATASET-SPLIT.csv)", p)
    m = _NAME_RE.match(p.stem)
    if m is None:
        raise BopInputError(
            "results file name must be METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].csv with no '_' in METHOD "
            f"(got '{p.name}')",
            p,
        )
    return m.groupdict()


def result_filename(method: str, dataset: str, split: str = "test", split_type: str | None = None) -> str:
    """A valid BOP file name; '_' in ``method`` becomes '-' (the toolkit splits the name at '_')."""
    method = re.sub(r"[_\s,]+", "-", str(method)).strip("-") or "method"
    name = f"{method}_{dataset}-{split}" + (f"-{split_type}" if split_type else "")
    return name + ".csv"


# ---------------------------------------------------------------------------------------------
# Writer / reader
# ---------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest string that round-trips the float64 exactly


def format_row(e: Estimate) -> str:
    R = " ".join(_fmt(v) for v in e.R.reshape(9))
    t = " ".join(_fmt(v) for v in e.t.reshape(3))
    return f"{e.scene_id},{e.im_id},{e.obj_id},{_fmt(e.score)},{R},{t},{_fmt(e.time)}"


def write_csv(path, estimates: Iterable[Estimate], *, check_name: bool = True) -> Path:
    """Write estimates as an exact BOP19 CSV (atomic). Raises BopInputError for a bad file name,
    a non-finite number, or images whose estimates carry different times."""
    path = Path(path)
    if check_name:
        parse_result_filename(path)
    ests = [e if isinstance(e, Estimate) else Estimate(**e) for e in estimates]
    times: dict[tuple[int, int], float] = {}
    for i, e in enumerate(ests):
        vals = np.concatenate([e.R.reshape(9), e.t, [e.score, e.time]])
        if not np.all(np.isfinite(vals)):
            raise BopInputError(
                f"estimate {i} (scene {e.scene_id}, image {e.im_id}, object {e.obj_id}) has NaN or inf", path
            )
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time) > TIME_TOLERANCE_S:
            raise BopInputError(
                f"scene {e.scene_id} image {e.im_id}: estimates carry different times "
                f"({times[key]} s and {e.time} s); {TIME_DIGITS_NOTE}",
                path,
            )
        times.setdefault(key, e.time)
    atomic_write_text(path, "\n".join([HEADER] + [format_row(e) for e in ests]) + "\n")
    return path


def _parse_line(line: str, line_no: int, problems: list[Problem] | None, dataset_obj_ids=None):
    """Parse one data line; append problems (or raise when ``problems`` is None). Returns an
    Estimate or None."""
    found: list[Problem] = []

    def bad(msg, fld=None, severity="error"):
        found.append(Problem(line_no, msg, severity, fld))

    if line.strip() == "":
        bad("blank line (the toolkit fails on it)")
    elif '"' in line or "'" in line:
        bad("quoted field (BOP CSV has no quoting)")
    fields = line.split(",")
    est = None
    if not found:
        if len(fields) != 7:
            bad(f"expected 7 comma-separated fields (scene_id,im_id,obj_id,score,R,t,time), got {len(fields)}")
        else:
            ints = []
            for name, s in zip(("scene_id", "im_id", "obj_id"), fields[:3]):
                try:
                    v = int(s)
                    if v < 0:
                        bad(f"{name} must be >= 0, got {v}", name)
                    ints.append(v)
                except ValueError:
                    bad(f"{name} must be an integer, got '{s.strip()}'", name)

            def floats(s, n, name):
                parts = s.split()
                if len(parts) != n:
                    bad(f"{name} must hold {n} space-separated numbers, got {len(parts)}", name)
                    return None
                try:
                    a = np.array([float(x) for x in parts], dtype=np.float64)
                except ValueError:
                    bad(f"{name} holds a non-number ('{s.strip()}')", name)
                    return None
                if not np.all(np.isfinite(a)):
                    bad(f"{name} holds NaN or inf", name)
                    return None
                return a

            score = floats(fields[3], 1, "score")
            R = floats(fields[4], 9, "R")
            t = floats(fields[5], 3, "t")
            tm = floats(fields[6], 1, "time")
            if R is not None:
                Rm = R.reshape(3, 3)
                dev = float(np.abs(Rm.T @ Rm - np.eye(3)).max())
                det = float(np.linalg.det(Rm))
                if dev > ORTHONORMAL_TOL:
                    bad(f"R is not orthonormal (max |R^T R - I| = {dev:.3g} > {ORTHONORMAL_TOL})", "R")
                elif det < 0:
                    bad(f"R is a reflection (det = {det:.3g}), not a rotation", "R")
            if t is not None and t[2] <= 0:
                bad(f"t_z = {t[2]:g} mm: the object is not in front of the camera", "t", "warning")
            if tm is not None and tm[0] < 0:
                bad("negative time: the toolkit then reports average time -1", "time", "warning")
            if len(ints) == 3 and dataset_obj_ids is not None and ints[2] not in dataset_obj_ids:
                bad(
                    f"obj_id {ints[2]} is not an object of the dataset (known: {', '.join(map(str, dataset_obj_ids))})",
                    "obj_id",
                )
            if not any(p.severity == "error" for p in found):
                est = Estimate(ints[0], ints[1], ints[2], score[0], R.reshape(3, 3), t, tm[0])
    if problems is None:
        errs = [p for p in found if p.severity == "error"]
        if errs:
            raise BopInputError(errs[0].message, None, line_no)
    else:
        problems.extend(found)
    return est


def read_csv(path) -> list[Estimate]:
    """Read a BOP19 CSV (header optional, as in the toolkit). Raises BopInputError naming the
    file and line of the first malformed row."""
    path = Path(path)
    if not path.is_file():
        raise BopInputError("results file not found", path)
    out = []
    with open(path, newline="") as f:
        for line_no, raw in enumerate(f, 1):
            line = raw.rstrip("\r\n")
            if line_no == 1 and HEADER in line:
                continue
            try:
                est = _parse_line(line, line_no, None)
            except BopInputError as exc:
                raise BopInputError(str(exc).split(": ", 1)[-1], path, line_no) from None
            out.append(est)
    return out


def average_time_per_image(estimates: Sequence[Estimate]) -> float:
    """The toolkit's bop19_average_time_per_image: mean over the images present (first time of each
    image), -1 when any estimate has a negative time."""
    times: dict[tuple[int, int], float] = {}
    for e in estimates:
        if e.time < 0:
            return -1.0
        times.setdefault((e.scene_id, e.im_id), e.time)
    return float(np.mean(list(times.values()))) if times else -1.0


# ---------------------------------------------------------------------------------------------
# Validator
# ---------------------------------------------------------------------------------------------


def _name_problems(path: Path, dataset: str | None) -> list[Problem]:
    """The file name's problems: not METHOD_DATASET-SPLIT.csv, or naming another dataset."""
    try:
        parts = parse_result_filename(path)
    except BopInputError as exc:
        return [Problem(None, str(exc).split(": ", 1)[-1], "error", "file name")]
    if dataset is not None and parts["dataset"] != dataset:
        what = f"file name names dataset '{parts['dataset']}', expected '{dataset}'"
        return [Problem(None, what, "error", "file name")]
    return []


def _row_problems(lines: list[str], start: int, problems: list, obj_set, image_ids) -> int:
    """Check the rows ``lines[start:]`` (line numbers from 1), appending to ``problems``: each row's
    fields (_parse_line), one time per image, images outside ``image_ids``, duplicated rows.
    Returns the number of rows that parsed."""
    times: dict[tuple[int, int], tuple[float, int]] = {}
    seen: dict[tuple, int] = {}
    n_rows = 0
    for idx in range(start, len(lines)):
        line_no = idx + 1
        line = lines[idx].rstrip("\r")
        est = _parse_line(line, line_no, problems, obj_set)
        if est is None:
            continue
        n_rows += 1
        key = (est.scene_id, est.im_id)
        if key in times:
            t0, l0 = times[key]
            if abs(t0 - est.time) > TIME_TOLERANCE_S:
                problems.append(
                    Problem(
                        line_no,
                        f"time {est.time} s differs from {t0} s on line {l0} for scene "
                        f"{est.scene_id} image {est.im_id}; {TIME_DIGITS_NOTE}",
                        "error",
                        "time",
                    )
                )
        else:
            times[key] = (est.time, line_no)
        if image_ids is not None and key not in image_ids:
            problems.append(
                Problem(
                    line_no,
                    f"scene {est.scene_id} image {est.im_id} is not in the split (the row is ignored by the scorer)",
                    "warning",
                )
            )
        row_key = (est.scene_id, est.im_id, est.obj_id, est.score, tuple(est.R.ravel()), tuple(est.t))
        if row_key in seen:
            problems.append(Problem(line_no, f"duplicate of line {seen[row_key]}", "warning"))
        else:
            seen[row_key] = line_no
    return n_rows


def validate_csv(
    path,
    dataset: str | None = None,
    obj_ids: Sequence[int] | None = None,
    image_ids: set[tuple[int, int]] | None = None,
    check_name: bool = True,
) -> list[Problem]:
    """All problems of a results file, each with its line: header, field count, numbers, NaN/inf,
    R orthonormal, obj_id known (``obj_ids`` or the named dataset's), consistent per-image time
    (within 1e-3 s, as the toolkit), file name (METHOD without '_', DATASET matching ``dataset``),
    and as warnings: images not in ``image_ids`` (scored as nothing), duplicated rows, negative
    times, t_z <= 0. An empty list means the file is valid."""
    path = Path(path)
    problems: list[Problem] = []
    if not path.is_file():
        return [Problem(None, "file not found")]
    if check_name:
        problems += _name_problems(path, dataset)
    if obj_ids is None and dataset is not None:
        from .dataset import DATASET_PARAMS

        if dataset in DATASET_PARAMS:
            obj_ids = DATASET_PARAMS[dataset].obj_ids
    obj_set = tuple(sorted(int(o) for o in obj_ids)) if obj_ids is not None else None

    try:
        with open(path, newline="") as f:
            lines = f.read().split("\n")
    except UnicodeDecodeError:
        return problems + [Problem(None, "not a text file (UTF-8)")]
    if lines and lines[-1] == "":
        lines = lines[:-1]  # the final newline
    if not "".join(lines).strip():
        return problems + [Problem(None, "empty file (the toolkit rejects empty results)")]
    first = lines[0].rstrip("\r")
    start = 1
    if first.strip() != HEADER:
        if HEADER in first:
            problems.append(Problem(1, f"header line has extra characters (expected exactly '{HEADER}')", "warning"))
        else:
            problems.append(Problem(1, f"missing header '{HEADER}'"))
            start = 0
    n_rows = _row_problems(lines, start, problems, obj_set, image_ids)
    if n_rows == 0 and not any(p.severity == "error" and p.line is not None for p in problems):
        problems.append(Problem(None, "no estimates (the toolkit rejects empty results)"))
    return problems


# ---------------------------------------------------------------------------------------------
# CLI: bop-oneviewall check FILE.csv [--dataset NAME] [--bop-path DIR]
# ---------------------------------------------------------------------------------------------


def add_parser(subparsers):
    p = subparsers.add_parser(
        "check",
        help="validate a BOP19 results CSV (exit 1 with line-numbered problems if invalid)",
        description="Validate a BOP19 results CSV: the official toolkit's checks and more. Stricter than "
        "the toolkit on purpose: a row whose obj_id is not an object of --dataset is an error here (the "
        "toolkit's check accepts it and its eval ignores it; `bop-oneviewall eval` does the same, warns once "
        "and counts the rows in scores_bop19.json), so that an upload never carries rows that score nothing.",
    )
    p.add_argument("csv", metavar="FILE.csv")
    p.add_argument("--dataset", default=None, help="dataset name (checks obj_ids and the file name)")
    p.add_argument("--bop-path", default=None, help="dataset root; with --dataset also checks image ids")
    p.add_argument("--split", default="test")
    p.add_argument("--max-problems", type=int, default=50, help="print at most this many problems")
    return p


def main(args) -> int:
    obj_ids = image_ids = None
    dataset = args.dataset
    if dataset is not None and args.bop_path is not None:
        from .dataset import BopDataset

        ds = BopDataset(dataset, args.bop_path, split=args.split)
        obj_ids = ds.params.obj_ids
        image_ids = {(s, i) for s in ds.scene_ids for i in ds.scene(s).im_ids}
    elif dataset is not None:
        from .dataset import dataset_params

        obj_ids = dataset_params(dataset).obj_ids
    problems = validate_csv(args.csv, dataset=dataset, obj_ids=obj_ids, image_ids=image_ids)
    errors = [p for p in problems if p.severity == "error"]
    warnings = [p for p in problems if p.severity != "error"]
    shown = (errors + warnings)[: max(args.max_problems, 0)]
    for p in shown:
        print(p.format(args.csv), file=sys.stderr if p.severity == "error" else sys.stdout)
    hidden = len(problems) - len(shown)
    if hidden > 0:
        print(f"... and {hidden} more", file=sys.stderr)
    if errors:
        print(f"INVALID: {args.csv}: {len(errors)} error(s), {len(warnings)} warning(s)", file=sys.stderr)
        return 1
    print(f"OK: {args.csv}" + (f" ({len(warnings)} warning(s))" if warnings else ""))
    return 0
