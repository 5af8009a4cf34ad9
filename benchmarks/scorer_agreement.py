"""Agreement of the bundled scorers with the official BOP toolkit: ours minus the toolkit's scores
(``expected_bop_toolkit_scores.json``, computed by the toolkit at the commit it names) on every CSV of
``<bop-path>/results``, all error types, pooled and per object. Writes results/scorer_agreement.md
(the table the README quotes).

    python benchmarks/scorer_agreement.py [--bop-path ../shared/data/bop] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bop_oneviewall.io import atomic_write_text  # noqa: E402
from bop_toolkit_adapter.eval.api import ALL_ERRORS, evaluate  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402

AR_KEYS = {
    "bop19_average_recall_vsd": "AR_VSD",
    "bop19_average_recall_mssd": "AR_MSSD",
    "bop19_average_recall_mspd": "AR_MSPD",
    "bop19_average_recall": "AR",
}
AD_KEYS = {"add_s_0.1d": "ADD(-S)_0.1d_recall", "add_0.1d": "ADD_0.1d_recall", "adi_0.1d": "ADI_0.1d_recall"}
PER_OBJ = {
    "AR_VSD": "AR_VSD",
    "AR_MSSD": "AR_MSSD",
    "AR_MSPD": "AR_MSPD",
    "AR": "AR",
    "add_s_0.1d": "ADD(-S)_0.1d",
    "add_0.1d": "ADD_0.1d",
    "adi_0.1d": "ADI_0.1d",
}
TOL = {"AR": 2e-4, "ADD": 1e-6}


def compare(scores: dict, expected: dict) -> dict:
    """{our key: ours - theirs} pooled, and {our key: max |ours - theirs| over objects}."""
    diff = {k: scores[k] - expected[v] for k, v in {**AR_KEYS, **AD_KEYS}.items() if k in scores and v in expected}
    per = expected.get("per_object", {})
    worst = {}
    for ours, theirs in PER_OBJ.items():
        for o, want in per.get(theirs, {}).items():
            got = scores["per_object"].get(str(o), {}).get(ours)
            if got is not None:
                worst[ours] = max(worst.get(ours, 0.0), abs(got - want))
    return {"pooled": diff, "per_object_max_abs": worst}


def _fmt(x: float) -> str:
    return "0" if x == 0 else f"{x:+.1e}"


def markdown(rows: list[tuple[str, dict, float]], meta: dict, cmd: str) -> str:
    lines = [
        "# Bundled scorers vs the official BOP toolkit",
        "",
        f"Command: `{cmd}`  ",
        f"Reference: `expected_bop_toolkit_scores.json`, the toolkit at commit "
        f"{meta.get('bop_toolkit', {}).get('commit', '?')} ({meta.get('bop_toolkit', {}).get('renderer', '?')}), "
        f"{meta.get('dataset')} {meta.get('split')} split, {meta.get('n_images')} images, "
        f"{meta.get('n_targets')} targets.",
        "",
        "Ours minus the toolkit's, pooled over the dataset (tolerances: 2e-4 for the AR terms, 1e-6 for "
        "the 0.1d recalls):",
        "",
        "| CSV | AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S) 0.1d | ADD 0.1d | ADI 0.1d | ours (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, c, sec in rows:
        d = c["pooled"]
        lines.append(
            f"| {name.replace('_lmo-test.csv', '')} | "
            + " | ".join(_fmt(d[k]) if k in d else "-" for k in [*AR_KEYS, *AD_KEYS])
            + f" | {sec:.1f} |"
        )
    lines += [
        "",
        "Largest |ours - toolkit| over the objects (per-object recalls):",
        "",
        "| CSV | " + " | ".join(PER_OBJ) + " |",
        "|---|" + "---|" * len(PER_OBJ),
    ]
    for name, c, _ in rows:
        w = c["per_object_max_abs"]
        lines.append(
            f"| {name.replace('_lmo-test.csv', '')} | "
            + " | ".join((_fmt(w[k]).lstrip("+") if k in w else "-") for k in PER_OBJ)
            + " |"
        )
    ok = all(abs(v) <= (TOL["AR"] if k in AR_KEYS else TOL["ADD"]) for _, c, _ in rows for k, v in c["pooled"].items())
    lines += [
        "",
        f"All pooled differences within tolerance: {'yes' if ok else 'NO'}. MSSD, MSPD and the ADD "
        "family are computed with the toolkit's formulas in float64; VSD differences come from single "
        "pixels where the bundled rasteriser and the toolkit's OpenGL (vispy, llvmpipe) renderer disagree.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bop-path", default=str(REPO.parent / "shared" / "data" / "bop"))
    ap.add_argument("--dataset", default="lmo")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", default=None, help="comma-separated CSV names (default: all in the JSON)")
    ap.add_argument("--out", default=str(REPO / "results" / "scorer_agreement.md"))
    args = ap.parse_args(argv)
    bop = Path(args.bop_path)
    ref = json.loads((bop / "results" / "expected_bop_toolkit_scores.json").read_text())
    names = args.only.split(",") if args.only else list(ref["results"])
    rows = []
    for name in names:
        ds = BopDataset(args.dataset, bop)
        t0 = time.perf_counter()
        s = evaluate(ds, bop / "results" / name, None, errors=ALL_ERRORS, progress=False, workers=args.workers)
        rows.append((name, compare(s, ref["results"][name]), time.perf_counter() - t0))
        print(name, {k: _fmt(v) for k, v in rows[-1][1]["pooled"].items()}, f"{rows[-1][2]:.1f} s", flush=True)
    cmd = " ".join(["python", "benchmarks/scorer_agreement.py"] + (argv if argv is not None else sys.argv[1:]))
    atomic_write_text(Path(args.out), markdown(rows, ref, cmd))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
