"""Outputs of a scoring run: ``scores_bop19.json`` (the toolkit's keys plus ours), ``summary.md``
(headline scores, per object, per scene) and ``per_object_recall.png``, written as one set: into a
staging folder, then published together (:mod:`.publish`), so that no partial set is ever left
under the final names. Also the eval driver's reports (written by ``evaluation.evaluate_run``):
``eval.md`` (:func:`write_eval_md`, :func:`write_eval_md_bop24`) and the per-estimate errors table
(:func:`errors_markdown`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bop_oneviewall.io import atomic_path, atomic_write_text

from ..integrity.fingerprint import code_version
from .constants import HEADLINE_KEYS


def command_block(command: str) -> list[str]:
    """The lines of a Markdown report's "Command:" section (the command in a code block)."""
    return ["Command:", "", "```", command, "```", ""]


def _f(x, digits=4):
    return "-" if x is None else f"{x:.{digits}f}"


def summary_markdown(scores: dict) -> str:
    """A readable Markdown summary: headline scores, then one row per object."""
    lines = [
        f"# BOP19 scores: {scores.get('method') or 'results'} on {scores.get('dataset')} ({scores.get('split')})",
        "",
        f"Results file: `{scores.get('results_file')}`; {scores.get('n_estimates')} estimates, "
        f"{scores.get('n_estimates_scored')} scored against {scores.get('n_targets')} targets"
        + (
            f"; {scores['n_estimates_foreign_obj']} rows of obj_ids not in the dataset "
            f"({', '.join(scores.get('foreign_obj_ids', {}))}) ignored, as the toolkit does."
            if scores.get("n_estimates_foreign_obj")
            else "."
        ),
        "",
        "| AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S)-0.1d | ADD(-S) AUC 0-10 cm | time / image (s) |",
        "|---|---|---|---|---|---|---|",
        "| "
        + " | ".join(_f(scores.get(k)) for k in HEADLINE_KEYS)
        + f" | {_f(scores.get('bop19_average_time_per_image'), 3)} |",
        "",
        "## Per object",
        "",
        "| obj_id | name | targets | AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S)-0.1d | ADD(-S) AUC |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for o, d in scores.get("per_object", {}).items():
        lines.append(
            f"| {o} | {d.get('name') or ''} | {d.get('n_targets')} | "
            + " | ".join(_f(d.get(k)) for k in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "add_s_0.1d", "add_s_auc"))
            + " |"
        )
    if len(scores.get("per_scene", {})) > 1:
        lines += [
            "",
            "## Per scene",
            "",
            "| scene | AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S)-0.1d |",
            "|---|---|---|---|---|---|",
        ]
        for s, d in scores["per_scene"].items():
            lines.append(
                f"| {s} | "
                + " | ".join(_f(d.get(k)) for k in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "add_s_0.1d"))
                + " |"
            )
    t = scores.get("timings_s", {})
    if t:
        lines += ["", "Scoring time (s): " + ", ".join(f"{k} {v:.2f}" for k, v in t.items())]
    return "\n".join(lines) + "\n"


def warm_plotting() -> None:
    """Import what :func:`plot_per_object` needs (matplotlib, ~1 s), e.g. while the workers score; a
    failure is left for the plot itself to report."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401
    except Exception:  # noqa: BLE001
        pass


def plot_per_object(scores: dict, path) -> None:
    """Grouped bar chart of the per-object recalls (PNG, matplotlib Agg), written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib is heavy and only needed for the plot

    per = scores.get("per_object", {})
    keys = [k for k in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "add_s_0.1d") if any(k in d for d in per.values())]
    labels = [f"{o}\n{d.get('name') or ''}" for o, d in per.items()]
    x = np.arange(len(per))
    w = 0.8 / max(len(keys), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(per) + 2), 4.0), dpi=100)
    for j, k in enumerate(keys):
        ax.bar(
            x + (j - (len(keys) - 1) / 2) * w,
            [d.get(k, 0.0) or 0.0 for d in per.values()],
            w,
            label=k.replace("add_s_0.1d", "ADD(-S)-0.1d"),
        )
    ax.set_xticks(x)
    ax.set_xticklabels(labels, fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("recall")
    ax.set_title(
        f"{scores.get('method') or 'results'} on {scores.get('dataset')}: AR "
        f"{_f(scores.get('bop19_average_recall'), 3)}"
    )
    ax.legend(fontsize=7, ncol=len(keys), loc="upper center", bbox_to_anchor=(0.5, -0.15))
    fig.tight_layout()
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)


#: the files of :func:`write_outputs`
OUTPUT_NAMES = {"scores": "scores_bop19.json", "summary": "summary.md", "plot": "per_object_recall.png"}


def write_outputs(scores: dict, out_dir) -> dict[str, Path]:
    """Write ``scores_bop19.json``, ``summary.md`` and ``per_object_recall.png`` into ``out_dir``,
    all or none: written into a staging folder inside it, then published together (scores JSON
    last); an error or an interrupt on the way leaves the folder as it was. Returns their paths."""
    from .publish import Staging

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    staging = Staging(out)
    try:
        atomic_write_text(staging.path(OUTPUT_NAMES["scores"]), json.dumps(scores, indent=2) + "\n")
        atomic_write_text(staging.path(OUTPUT_NAMES["summary"]), summary_markdown(scores))
        plot_per_object(scores, staging.path(OUTPUT_NAMES["plot"]))
        staging.publish()
    finally:
        staging.discard()
    return {k: out / n for k, n in OUTPUT_NAMES.items()}


def errors_markdown(rows: list[dict], title: str) -> str:
    lines = [
        f"# {title}",
        "",
        "ad = ADD (ADI for symmetric objects) to the nearest GT instance of the object.",
        "",
        "| scene | image | obj | score | gt | visib | re (deg) | te (mm) | ADD (mm) | ADI (mm) | ad/diam | <0.1d |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["gt_id"] is None:
            lines.append(
                f"| {r['scene_id']} | {r['im_id']} | {r['obj_id']} | {r['score']:.3f} | - | - | - | - | - | - | - "
                f"| no GT |"
            )
        else:
            lines.append(
                f"| {r['scene_id']} | {r['im_id']} | {r['obj_id']} | {r['score']:.3f} | {r['gt_id']} | "
                f"{r['visib_fract']:.2f} | {r['re_deg']:.1f} | {r['te_mm']:.1f} | {r['add_mm']:.1f} | "
                f"{r['adi_mm']:.1f} | {r['ad_over_diameter']:.3f} | {'yes' if r['correct_0.1d'] else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def is_num(x) -> bool:
    try:
        float(x)
        return True
    except (TypeError, ValueError):
        return False


def write_eval_md(
    out_dir: Path,
    scores: dict,
    csv_path: Path,
    command: str,
    run_summary: dict | None = None,
    code_version: str | None = None,
):
    """``eval.md`` of a BOP19 eval (the eval driver): the headline scores, per object, the code
    version (None: now's) and the run's summary (``_run.json``, when there is one)."""
    lines = [
        f"# {csv_path.name}",
        "",
        *command_block(command),
        "| AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)-0.1d | time/image (s) |",
        "|---|---|---|---|---|---|",
        "| "
        + " | ".join(
            fmt(scores.get(k))
            for k in (
                "bop19_average_recall",
                "bop19_average_recall_vsd",
                "bop19_average_recall_mssd",
                "bop19_average_recall_mspd",
                "add_s_0.1d",
                "bop19_average_time_per_image",
            )
        )
        + " |",
        "",
    ]
    per = scores.get("per_object") or {}
    if per:
        cols = ["AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "add_s_0.1d"]
        lines += ["| obj | name | GT instances | " + " | ".join(cols) + " |", "|---" * (len(cols) + 3) + "|"]
        for obj in sorted(per, key=lambda o: int(o)):
            d = per[obj]
            lines.append(
                f"| {obj} | {d.get('name') or '-'} | {d.get('n_targets', '-')} | "
                + " | ".join(fmt(d.get(c)) for c in cols)
                + " |"
            )
        lines.append("")
    lines += [f"Code (at the start of this command): {code_version or code_version_text()}.", ""]
    if run_summary:
        lines += [
            f"Run: {run_summary.get('n_images')} images, {run_summary.get('n_estimates')} estimates, "
            f"{run_summary.get('n_skipped')} skipped, {run_summary.get('n_targets_without_detection')} targets "
            f"without detection; references: {run_summary.get('references')}.",
            "",
        ]
    (out_dir / "eval.md").write_text("\n".join(lines))


def code_version_text() -> str:
    """git commit of the package, plus the method files changed since (the run used the working tree)."""
    info = code_version()  # integrity.fingerprint
    if not info["commit"]:
        return "unknown"
    head = info["commit"][:7]
    if not info["dirty"]:
        return f"commit {head}"
    return f"commit {head} + uncommitted changes (diff sha256 {info['diff_sha256'][:12]})"


def fmt(v) -> str:
    return f"{float(v):.4f}" if is_num(v) else ("-" if v is None else str(v))


def write_eval_md_bop24(
    out_dir: Path,
    scores: dict,
    csv_path: Path,
    command: str,
    run_summary: dict | None = None,
    code_version: str | None = None,
):
    """``eval.md`` of a 6D detection task eval (BOP 2024, the eval driver): the toolkit's keys, the
    estimates kept and scored, the code version (None: now's) and the run's summary."""
    from .bop24 import SCORE_KEYS

    lines = [
        f"# {csv_path.name} (6D detection task, BOP 2024)",
        "",
        *command_block(command),
        "| " + " | ".join(SCORE_KEYS) + " |",
        "|---" * len(SCORE_KEYS) + "|",
        "| " + " | ".join(fmt(scores.get(k)) for k in SCORE_KEYS) + " |",
        "",
        f"Estimates: {scores['n_estimates']} ({scores['n_estimates_kept']} within the per-image cap, "
        f"{scores['n_estimates_scored']} scored).",
        "",
        f"Code (at the start of this command): {code_version or code_version_text()}.",
        "",
    ]
    if run_summary:
        lines += [
            f"Run: {run_summary.get('n_images')} images, {run_summary.get('n_estimates')} estimates, "
            f"{run_summary.get('n_skipped')} skipped; references: {run_summary.get('references')}.",
            "",
        ]
    (out_dir / "eval.md").write_text("\n".join(lines))
