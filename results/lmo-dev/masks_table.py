"""The mask-repair study's table (results/lmo-dev/masks.md) from its run_matrix configs
``masks-{before,noplane,after,k1}-{standard,lightweight}-{hard1,seg,sim}-held20``: AR, its terms, ADD(-S)-0.1d,
the CSV's time per image and per-object AR, before (``--set mask_refit=False --set mask_gate_frac=0 --set
mask_plane_cut=False``, the method as it was), after without the support-plane cut (``--set
mask_plane_cut=False``), after (the defaults), after with K = 1, and the best-of-K oracle of the after runs
(masks_oracle.json), on the 20 held-out images, default settings.

    python results/lmo-dev/masks_table.py [--out results/lmo-dev/masks.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

D = Path(__file__).resolve().parent
SOURCES = {"hard1": "hard-cnos (seed 1)", "seg": "seg-grabcut", "sim": "sim-cnos (mild, ../shared)"}
KEYS = [
    ("AR", "bop19_average_recall"),
    ("VSD", "bop19_average_recall_vsd"),
    ("MSSD", "bop19_average_recall_mssd"),
    ("MSPD", "bop19_average_recall_mspd"),
    ("ADD(-S)", "add_s_0.1d"),
    ("s/image", "bop19_average_time_per_image"),
]


def _scores(name: str) -> dict | None:
    p = D / name / "scores_bop19.json"
    return json.loads(p.read_text()) if p.is_file() else None


def _oracle() -> dict:
    """{run name: {"run": {...}, "oracle": {...}}} of masks_oracle.json (run_matrix.sh's masks_oracle:
    results/lmo-dev/oracle.py on the masks-after runs), {} when absent."""
    p = D / "masks_oracle.json"
    return json.loads(p.read_text()) if p.is_file() else {}


def table() -> str:
    out = [
        "# Mask repair (issue 14, item 2): held out",
        "",
        "Settings chosen on IMAGES20 (hard-cnos seed 0, seg-grabcut, sim-cnos; standard, upright pruning on);",
        "reported here on HELDOUT20 with default settings (standard: 240 hypotheses; lightweight: 14), K = 3,",
        "real LINEMOD references, scored by the bundled scorer (equal to the official toolkit).",
        "before = `--set mask_refit=False --set mask_gate_frac=0 --set mask_plane_cut=False` (the method without the",
        "repair), after = the defaults (`mask_refit=True`, `mask_gate_frac=0.7`, `mask_gate_min_drop=0.1`,",
        "`mask_plane_cut=True` with `mask_plane_tol_frac=0.02`, `mask_plane_min_mm=4`), after, no plane cut = the",
        "defaults with `--set mask_plane_cut=False` (the defaults until the support-plane cut, commit 6afe0bd).",
        "The support-plane cut (`masks.support_plane_cut`) was chosen on IMAGES20 (standard with upright pruning",
        "and lightweight; hard-cnos seed 0, seg-grabcut, sim-cnos): its tolerance among 0.02 D / 4 mm, 0.03 D / 5 mm",
        "and 0.04 D / 6 mm (0.02 / 4 the only one not below the defaults without the cut on any choice row), then",
        "its smallest cut: 0.02 of the mask's pixels with depth, then 0.1, because on the mild sim-cnos masks of",
        "IMAGES20 40 to 46 % of a cut smaller than a tenth was the object's own base band (17 % above; seg-grabcut:",
        "3 to 5 %). IMAGES20 with min cut 0.1 against the defaults without the cut: standard hard / seg / sim",
        "0.6188 / 0.3442 / 0.7070 vs 0.6121 / 0.3311 / 0.7080, lightweight 0.5491 / 0.3147 / 0.6242 vs",
        "0.5395 / 0.2584 / 0.6179 (min cut 0.02: 0.6160 / 0.3418 / 0.7186 and 0.5554 / 0.3201 / 0.6276).",
        "The held-out rows of the first choice (min cut 0.02) were seen before that second choice:",
        "standard sim-cnos 0.7555 (below the 0.7637 without the cut), seg 0.3280, hard 0.6963; so these held-out",
        "images have been seen for that one choice between two settings.",
        "Made by `bash results/lmo-dev/run_matrix.sh $MASKS` then `python results/lmo-dev/masks_table.py`.",
        "",
        "On the choice images (IMAGES20, standard, upright pruning on) the gate radius 0.6 D scored within 0.3",
        "points of 0.7 D (seg 0.3333 vs 0.3311, hard 0.6147 vs 0.6121, sim 0.7093 vs 0.7080) and was the default",
        "for one run (commit 2d074ef: the `after, gate 0.6` rows); held out it was lower on 5 of the 6 rows.",
        "0.7 D, the setting chosen first (it keeps more of the object's own pixels), stays the default; these",
        "held-out images have now been seen for that one choice between two settings.",
        "The time column is the CSV's time per image (s) on a shared 2-core machine: compare within a row pair only.",
        "after, K = 1 = the defaults with one detection per object (`--detections-per-object 1`); after, best of K =",
        "the K = 3 run's CSV with each target's estimates ranked by the bundled scorer's own errors (an oracle over",
        "the CSV's own estimates, `results/lmo-dev/oracle.py`; detections pruned by the run are not in the CSV).",
        "",
        "| mode | detections | | " + " | ".join(k for k, _ in KEYS) + " |",
        "|---|---|---|" + "---|" * len(KEYS),
    ]
    per_obj = []
    oracle = _oracle()
    for mode in ("standard", "lightweight"):
        for src, label in SOURCES.items():
            b, a = _scores(f"masks-before-{mode}-{src}-held20"), _scores(f"masks-after-{mode}-{src}-held20")
            i = _scores(f"masks-issue-{mode}-{src}-held20")
            g6 = _scores(f"masks-gate06-{mode}-{src}-held20")
            k1 = _scores(f"masks-k1-{mode}-{src}-held20")
            np_ = _scores(f"masks-noplane-{mode}-{src}-held20")
            optional = ("issue", "after, no plane cut", "after, gate 0.6", "after, K = 1")
            rows = (
                ("issue", i),
                ("before", b),
                ("after, no plane cut", np_),
                ("after", a),
                ("after, gate 0.6", g6),
                ("after, K = 1", k1),
            )
            for tag, s in rows:
                if s is None and tag in optional:
                    continue
                cells = ["-" if s is None else f"{float(s[v]):.{2 if k == 's/image' else 4}f}" for k, v in KEYS]
                out.append(f"| {mode} | {label} | {tag} | " + " | ".join(cells) + " |")
            orc = oracle.get(f"masks-after-{mode}-{src}-held20", {}).get("oracle")
            if orc is not None:
                cells = [f"{float(orc[k]):.4f}" if k in orc else "" for k, _ in KEYS]
                out.append(f"| {mode} | {label} | after, best of K (oracle) | " + " | ".join(cells) + " |")
            if a is not None and b is not None:
                d = float(a["bop19_average_recall"]) - float(b["bop19_average_recall"])
                tr = float(a["bop19_average_time_per_image"]) / max(float(b["bop19_average_time_per_image"]), 1e-9)
                out.append(f"| {mode} | {label} | **after - before** | **{d:+.4f}** | | | | | x{tr:.2f} |")
                if np_ is not None:
                    dp = float(a["bop19_average_recall"]) - float(np_["bop19_average_recall"])
                    tp = float(a["bop19_average_time_per_image"]) / max(
                        float(np_["bop19_average_time_per_image"]), 1e-9
                    )
                    out.append(f"| {mode} | {label} | **after - no plane cut** | **{dp:+.4f}** | | | | | x{tp:.2f} |")
                if i is not None:
                    di = float(a["bop19_average_recall"]) - float(i["bop19_average_recall"])
                    out.append(f"| {mode} | {label} | **after - issue** | **{di:+.4f}** | | | | | |")
                objs = sorted(set(a.get("per_object", {})) | set(b.get("per_object", {})), key=int)
                row = [f"{_ar(b, o):.3f} -> {_ar(a, o):.3f}" for o in objs]
                per_obj.append((mode, label, objs, row))
    if per_obj:
        out += ["", "Per object (AR before -> after):", ""]
        for mode, label, objs, row in per_obj:
            out += [
                f"{mode}, {label}:",
                "",
                "| " + " | ".join(f"obj {o}" for o in objs) + " |",
                "|" + "---|" * len(objs),
                "| " + " | ".join(row) + " |",
                "",
            ]
    return "\n".join(out) + "\n"


def _ar(s: dict, obj: str) -> float:
    e = s.get("per_object", {}).get(obj)
    if not isinstance(e, dict):
        return float("nan")
    return float(e.get("AR", float("nan")))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(D / "masks.md"))
    a = ap.parse_args()
    Path(a.out).write_text(table())
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
