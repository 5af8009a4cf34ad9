"""``make regress``: guard the method's accuracy in CI.

Runs the pipeline on small fixed suites, scores them with the bundled BOP scorers and compares AR
with the baseline recorded in ``results/regression_baseline.json``; exits 1 (with the drop, per
suite and per object) when AR falls more than the tolerance below it.

Suites:
    mini      the generated mini-split (make_mini, seed 0; references auto = its train split;
              its simulated CNOS detections), lightweight mode. Needs nothing else.
    lmo-dev5  when ../shared is present: the first 5 images of the LM-O dev split (image 3 with its
              real depth among them), the real LINEMOD references, the simulated CNOS detections,
              lightweight mode.

    python -m bop_toolkit_adapter.regress                 # check (all suites available)
    python -m bop_toolkit_adapter.regress --suites mini   # only the mini suite
    python -m bop_toolkit_adapter.regress --update        # record the current values as the baseline

The baseline is only rewritten with ``--update`` (deliberately); it then prints, per suite, by how
much AR moved. Tolerance: ``--tolerance`` (default: the baseline file's, else 0.02 AR).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from bop_oneviewall.io import atomic_write_json

from .errors import BopInputError

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = REPO / "results" / "regression_baseline.json"
DEFAULT_TOLERANCE = 0.02
SHARED = Path(os.environ.get("BOP_ONEVIEWALL_SHARED", REPO.parent / "shared")).resolve()


@dataclass
class Suite:
    name: str
    dataset: str
    bop_path: Path
    detections: str
    references: str
    mode: str = "lightweight"
    max_images: int | None = None


def available_suites(work_dir: Path, names=None, log=print) -> list[Suite]:
    """The suites to run (generating the mini-split under ``work_dir`` when asked for)."""
    want = set(names) if names else {"mini", "lmo-dev5"}
    unknown = want - {"mini", "lmo-dev5"}
    if unknown:
        raise BopInputError(f"--suites: unknown {sorted(unknown)} (known: mini, lmo-dev5)")
    suites = []
    if "mini" in want:
        from .sim.mini import make_mini

        m = make_mini(work_dir / "mini-data", seed=0)
        suites.append(Suite("mini", "mini", m.bop_path, str(m.detections), "auto"))
    if "lmo-dev5" in want:
        bop = SHARED / "data" / "bop"
        refs = SHARED / "data" / "references" / "linemod_real"
        dets = bop / "detections" / "sim-cnos_lmo-test.json"
        if (bop / "lmo").is_dir() and refs.is_dir() and dets.is_file():
            suites.append(Suite("lmo-dev5", "lmo", bop, str(dets), str(refs), max_images=5))
        elif names and "lmo-dev5" in names:
            raise BopInputError("suite lmo-dev5 needs ../shared/data (LM-O dev split, LINEMOD references)", SHARED)
        else:
            log(f"note: {SHARED} not found; suite lmo-dev5 skipped")
    return suites


def measure(suite: Suite, work_dir: Path, log=print) -> dict:
    """Run + evaluate one suite; returns {"AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "add_s_0.1d",
    "per_object": {obj: AR}, "seconds"}."""
    from .eval.api import evaluate
    from .formats.dataset import BopDataset

    t0 = time.perf_counter()
    out = work_dir / suite.name / f"oneviewall_{suite.dataset}-test.csv"
    _run_suite(suite, out)
    ds = BopDataset(suite.dataset, suite.bop_path)
    targets_file = _suite_targets(ds, suite, work_dir / suite.name)
    # an absolute targets file name replaces <root>/test_targets_bop19.json (pathlib join)
    scores = evaluate(
        ds,
        out,
        work_dir / suite.name / "eval",
        progress=False,
        **({"targets_filename": str(targets_file.resolve())} if targets_file else {}),
    )
    res = {
        k: float(scores[v])
        for k, v in (
            ("AR", "bop19_average_recall"),
            ("AR_VSD", "bop19_average_recall_vsd"),
            ("AR_MSSD", "bop19_average_recall_mssd"),
            ("AR_MSPD", "bop19_average_recall_mspd"),
            ("add_s_0.1d", "add_s_0.1d"),
        )
    }
    res["per_object"] = {str(o): round(float(d["AR"]), 4) for o, d in scores.get("per_object", {}).items() if "AR" in d}
    res["seconds"] = round(time.perf_counter() - t0, 1)
    log(
        f"{suite.name}: AR {res['AR']:.4f} (VSD {res['AR_VSD']:.4f}, MSSD {res['AR_MSSD']:.4f}, MSPD "
        f"{res['AR_MSPD']:.4f}), ADD(-S)-0.1d {res['add_s_0.1d']:.4f}, {res['seconds']} s"
    )
    return res


def _run_suite(suite: Suite, out: Path) -> None:
    """``bop-oneviewall run`` of the suite into ``out``; an empty or invalid CSV is no measurement."""
    from .run import add_arguments, run_from_args

    argv = ["--dataset", suite.dataset, "--bop-path", str(suite.bop_path), "--detections", suite.detections]
    argv += ["--references", suite.references, "--mode", suite.mode, "--out", str(out), "--no-resume", "--quiet"]
    if suite.max_images:
        argv += ["--max-images", str(suite.max_images)]
    args = add_arguments(argparse.ArgumentParser()).parse_args(argv)
    res = run_from_args(args, log=lambda *a: None)
    if res.n_estimates == 0 or res.problems:
        why = (
            "estimated nothing"
            if res.n_estimates == 0
            else f"wrote a CSV that fails the check ({res.problems[0].message})"
        )
        raise BopInputError(f"suite {suite.name}: the run {why}", out)


def _suite_targets(ds, suite: Suite, folder: Path) -> Path | None:
    """A targets file of the suite's images only (its first ``max_images``: the other targets would
    count as misses), or None for a suite over the whole split."""
    if not suite.max_images:
        return None
    from .run import select_images

    tb = defaultdict(dict)
    for tg in ds.targets():
        tb[(tg.scene_id, tg.im_id)][tg.obj_id] = tg.inst_count
    images = set(select_images(tb, None, suite.max_images))
    targets = [
        {"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": t.obj_id, "inst_count": t.inst_count}
        for t in ds.targets()
        if (t.scene_id, t.im_id) in images
    ]
    return _subset_targets(ds, targets, folder)


def _subset_targets(ds, targets, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "targets_subset.json"
    p.write_text(json.dumps(targets))
    return p


def compare(results: dict, baseline: dict, tolerance: float) -> list[str]:
    """Failure messages (empty = pass): a suite whose AR is more than ``tolerance`` below its baseline;
    each message gives the drop and the objects that dropped most."""
    failures = []
    for name, res in results.items():
        base = baseline.get("suites", {}).get(name)
        if base is None:
            continue
        drop = base["AR"] - res["AR"]
        if drop > tolerance:
            per = []
            for o, b in sorted(base.get("per_object", {}).items(), key=lambda kv: int(kv[0])):
                now = res.get("per_object", {}).get(o)
                if now is not None and b - now > 1e-9:
                    per.append((b - now, f"obj {o}: {b:.3f} -> {now:.3f} (-{b - now:.3f})"))
            per.sort(key=lambda x: -x[0])
            where = "; ".join(p[1] for p in per) or "no single object (spread over all)"
            failures.append(
                f"{name}: AR dropped by {drop:.4f} (baseline {base['AR']:.4f}, now {res['AR']:.4f}, "
                f"tolerance {tolerance}); where: {where}"
            )
    return failures


def _git_commit() -> str | None:
    try:
        return (
            subprocess.run(
                ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        return None


def write_baseline(path: Path, results: dict, old: dict | None, tolerance: float, log=print):
    suites = dict((old or {}).get("suites", {}))
    for name, res in results.items():
        prev = suites.get(name)
        if prev is not None:
            log(f"baseline {name}: AR {prev['AR']:.4f} -> {res['AR']:.4f} ({res['AR'] - prev['AR']:+.4f})")
        else:
            log(f"baseline {name}: AR {res['AR']:.4f} (new)")
        suites[name] = {k: v for k, v in res.items() if k != "seconds"}
    data = {
        "tolerance": tolerance,
        "updated": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": _git_commit(),
        "command": "python -m bop_toolkit_adapter.regress --update",
        "note": "AR of the lightweight mode on each suite; make regress fails when AR falls more than "
        "'tolerance' below. Rewrite only deliberately (--update).",
        "suites": suites,
    }
    atomic_write_json(path, data)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bop_toolkit_adapter.regress",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--baseline", type=Path, default=DEFAULT_BASELINE)
    p.add_argument("--work", type=Path, default=REPO / "work_dirs" / "regress")
    p.add_argument("--suites", default=None, help="comma-separated: mini, lmo-dev5 (default: all available)")
    p.add_argument("--tolerance", type=float, default=None)
    p.add_argument("--update", action="store_true", help="record the current values as the new baseline")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    try:
        names = [s.strip() for s in args.suites.split(",") if s.strip()] if args.suites else None
        suites = available_suites(args.work, names)
        results = {s.name: measure(s, args.work) for s in suites}
        old = json.loads(args.baseline.read_text()) if args.baseline.is_file() else None
        tol = args.tolerance if args.tolerance is not None else float((old or {}).get("tolerance", DEFAULT_TOLERANCE))
        if args.update:
            write_baseline(args.baseline, results, old, tol)
            print(f"baseline written: {args.baseline}")
            return 0
        if old is None:
            print(f"error: no baseline {args.baseline}; record one with --update", file=sys.stderr)
            return 2
        missing = [n for n in results if n not in old.get("suites", {})]
        for n in missing:
            print(f"note: suite {n} has no baseline yet (record it with --update)")
        failures = compare(results, old, tol)
        if failures:
            for f in failures:
                print(f"REGRESSION {f}", file=sys.stderr)
            return 1
        for n, r in results.items():
            if n in old.get("suites", {}):
                print(
                    f"ok {n}: AR {r['AR']:.4f} vs baseline {old['suites'][n]['AR']:.4f} "
                    f"({r['AR'] - old['suites'][n]['AR']:+.4f}, tolerance {tol})"
                )
        return 0
    except BopInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
