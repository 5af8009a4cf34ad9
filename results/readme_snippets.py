"""Build the README's generated blocks (``results/readme/NAME.md``) from the files under results/.

    python results/readme_snippets.py

Each snippet is made only from outputs of the project's own commands (``make results``): the LM-O
dev matrix (``results/lmo-dev/<config>/scores_bop19.json``), the scorer agreement table
(``results/scorer_agreement.md``) and the speed benchmarks (``results/bench_*.json``). Figures quoted
from elsewhere (the paper, the official toolkit's scores of the MegaPose submission) are read from
the files that hold them (``results/cited.json``, ``../shared/data/bop/results``), each with its source.
A snippet whose inputs are missing says so instead of showing a figure.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
LMO = RESULTS / "lmo-dev"
OUT = RESULTS / "readme"
SHARED = Path(os.environ.get("BOP_ONEVIEWALL_SHARED", REPO.parent / "shared"))
STAMP = os.environ.get("BOP_ONEVIEWALL_PROVENANCE", "")


def pct(x) -> str:
    return "-" if x is None else f"{100 * float(x):.1f}"


def scores(config: str) -> dict | None:
    p = LMO / config / "scores_bop19.json"
    return json.loads(p.read_text()) if p.is_file() else None


def n_images(config: str) -> int | None:
    """Images scored: the targets subset of a partial run, else the run's own record."""
    p = LMO / config / "targets_evaluated.json"
    if p.is_file():
        return len({(x["scene_id"], x["im_id"]) for x in json.loads(p.read_text())})
    r = LMO / config / "oneviewall_lmo-test_run.json"
    return json.loads(r.read_text()).get("n_images") if r.is_file() else None


KEYS = ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
        "bop19_average_recall_mspd", "add_s_0.1d")

# (label, mode, configs): one config gives a full row; several give "a / b / c" in the AR and ADD columns
ROWS = [
    ("real LINEMOD (one real crop per object)", "standard, pruned (80)", ["real-standard"]),
    ("rendered (CAD model, one view)", "standard, pruned (80)", ["rendered-standard"]),
    ("real LINEMOD", "lightweight (14)", ["real-lightweight"]),
    ("real LINEMOD, GT masks instead of detections", "lightweight (14)", ["gt-masks-lightweight"]),
    ("real LINEMOD: lightweight / standard pruned / full (240)", "", ["modes-on10-lightweight", "modes-on10-standard",
                                                                     "full-on10"]),
    ("real LINEMOD, mirror fusion auto / on / off", "lightweight (14)", ["lightweight-on20",
                                                                          "mirror-on-lightweight-on20",
                                                                          "mirror-off-lightweight-on20"]),
    ("BOP frame (most visible instance in another image)", "lightweight (14)", ["bopframe-lightweight-on10"]),
]


def lmo_dev_table() -> str:
    lines = ["| references | mode (N) | images | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)-0.1d |",
             "|---|---|---|---|---|---|---|---|"]
    for label, mode, configs in ROWS:
        got = [scores(c) for c in configs]
        if any(g is None for g in got):
            lines.append(f"| {label} | {mode} | not run | | | | | |")
            continue
        if len(got) == 1:
            s = got[0]
            cells = [f"**{pct(s[KEYS[0]])}**"] + [pct(s.get(k)) for k in KEYS[1:]]
        else:
            cells = [" / ".join(pct(s[KEYS[0]]) for s in got), "", "", "",
                     " / ".join(pct(s.get("add_s_0.1d")) for s in got)]
        lines.append(f"| {label} | {mode} | {n_images(configs[0])} | " + " | ".join(cells) + " |")
    lines += cited_rows()
    lines += ["", f"{STAMP} Per-object tables and the command of every row: "
              "[`results/lmo-dev/README.md`](results/lmo-dev/README.md)."]
    return "\n".join(lines) + "\n"


def cited_rows() -> list[str]:
    """MegaPose's real submission as the official toolkit scored it, and the paper's LM-O figures."""
    rows = []
    exp = SHARED / "data" / "bop" / "results" / "expected_bop_toolkit_scores.json"
    if exp.is_file():
        mp = json.loads(exp.read_text()).get("results", {}).get("test-megapose_lmo-test.csv")
        if mp:
            rows.append("| *MegaPose (CAD model, real CNOS), its real submission, official toolkit* | | 100 | "
                        + " | ".join(f"*{pct(mp.get(k))}*" for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD",
                                                                    "ADD(-S)_0.1d_recall")) + " |")
    cited = RESULTS / "cited.json"
    if cited.is_file():
        for c in json.loads(cited.read_text()).get("rows", []):
            rows.append(f"| *{c['label']}* | {c.get('mode', '')} | | " + " | ".join(
                f"*{pct(c.get(k))}*" if c.get(k) is not None else "" for k in KEYS) + " |")
    return rows


# (detections, K, config): the same 20 images (the held-out rows: 20 others and a new draw of the hard
# detections), standard mode with pruning, real LINEMOD references
K_ROWS = [("sim-cnos (../shared)", "1", "sim-k1-standard-on20"), ("sim-cnos (../shared)", "3 (default)", "real-standard-on20"),
          ("hard-cnos (detection_sim, seed 0)", "1", "hard-k1-standard-on20"),
          ("hard-cnos (detection_sim, seed 0)", "3 (default)", "hard-standard-on20"),
          ("held out: hard-cnos seed 1, 20 other images", "1", "heldout-hard1-k1"),
          ("held out: hard-cnos seed 1, 20 other images", "3 (default)", "heldout-hard1")]
BOP24_KEYS = ("bop24_mAP", "bop24_mAP_mssd", "bop24_mAP_mssd_mm", "bop24_mAP_mspd")


def detections_k() -> str:
    """AR with one detection per target object vs the default K, on the mild and the hard detections,
    and the 6D-detection task (bop24 mAP) on the same images."""
    lines = ["| detections | K | images | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)-0.1d | estimates |",
             "|---|---|---|---|---|---|---|---|---|"]
    for dets, k, config in K_ROWS:
        s = scores(config)
        if s is None:
            lines.append(f"| {dets} | {k} | not run | | | | | | |")
            continue
        lines.append(f"| {dets} | {k} | {n_images(config)} | **{pct(s[KEYS[0]])}** | "
                     + " | ".join(pct(s.get(x)) for x in KEYS[1:]) + f" | {s.get('n_estimates')} |")
    lines += ["", "6D detection task (`--task detection`: every detection above the score floor, at most 100 "
              "estimates per image; bop24 mAP, %):", "",
              "| detections | images | bop24_mAP | MSSD | MSSD (mm) | MSPD | estimates |", "|---|---|---|---|---|---|---|"]
    for dets, config in (("sim-cnos (../shared)", "task-detection-sim-on20"),
                         ("hard-cnos (detection_sim, seed 0)", "task-detection-hard-on20")):
        p = LMO / config / "scores_bop24.json"
        if not p.is_file():
            lines.append(f"| {dets} | not run | | | | | |")
            continue
        b = json.loads(p.read_text())
        d = LMO / config / "scores_bop24_details.json"
        n_est = json.loads(d.read_text()).get("n_estimates", "") if d.is_file() else ""
        lines.append(f"| {dets} | 20 | **{pct(b.get(BOP24_KEYS[0]))}** | "
                     + " | ".join(pct(b.get(x)) for x in BOP24_KEYS[1:]) + f" | {n_est} |")
    sweep = LMO / "exponent_sweep.md"
    if sweep.is_file():
        table = [ln for ln in sweep.read_text().splitlines() if ln.startswith("|")]
        lines += ["", "The exponent of the detector's score (`results/lmo-dev/exponent_sweep.py`: the K = 3 runs "
                  "re-scored from their caches; AR, %; bold: the default):", "", *table]
    lines += ["", f"{STAMP} Commands: `results/lmo-dev/run_matrix.sh` (configs {', '.join(c for _, _, c in K_ROWS)}, "
              "task-detection-sim-on20, task-detection-hard-on20), `results/lmo-dev/exponent_sweep.py`."]
    return "\n".join(lines) + "\n"


def agreement() -> str:
    p = RESULTS / "scorer_agreement.md"
    if not p.is_file():
        return "Not measured yet: run `make results` (step `agreement`).\n"
    body = [ln for ln in p.read_text().splitlines() if not ln.startswith("# ")]
    return "\n".join(body).strip() + "\n"


def excerpt(name: str, n_tables: int = 1, what: str = "") -> str:
    """The metadata lines and the first ``n_tables`` tables of ``results/NAME`` (a benchmark's output),
    with a link to the whole file; says how to make it when it is missing."""
    p = RESULTS / name
    if not p.is_file():
        return f"Not measured yet: `make results` writes `results/{name}`{what}.\n"
    out, tables, in_table = [], 0, False
    for ln in p.read_text().splitlines():
        if ln.startswith("# "):
            continue
        if ln.startswith("## "):  # a section of the file: a sub-sub-heading inside the README's section
            ln = "#### " + ln[3:]
        if ln.startswith("|"):
            in_table = True
        elif in_table:
            tables, in_table = tables + 1, False
            if tables == n_tables:
                break
        out.append(ln)
    return "\n".join(out).strip() + f"\n\nWhole table: [`results/{name}`](results/{name}).\n"


SNIPPET_SOURCES = {
    "lmo-dev": lmo_dev_table,
    "scorer-agreement": agreement,
    "detections-k": detections_k,
    "speed-pipeline": lambda: excerpt("bench_pipeline.md", what=" (`make bench`)"),
    "speed-eval": lambda: excerpt("bench_eval.md", what=" (`make bench-eval`)"),
    "speed-vs-base": lambda: excerpt("bench_speed_head.md", n_tables=2, what=" (`bench_speed.py --base cc2d3d7`)"),
    "speed-eval-scaling": lambda: excerpt("bench_eval_scaling.md"),
    "speed-scale": lambda: excerpt("bench_scale.md", n_tables=2, what=" (`make bench-scale`)"),
}


def main() -> None:
    OUT.mkdir(exist_ok=True)
    for name, make in SNIPPET_SOURCES.items():
        text = make()
        (OUT / f"{name}.md").write_text(text)
        print(f"wrote {OUT / name}.md")


if __name__ == "__main__":
    main()
