"""References from BOP-H3 onboarding folders (model-free track): pick one frame per object.

Layout (BOP toolkit docs/bop_datasets_format.md): ``<dataset>/onboarding_static/obj_{id:06d}_{up|down}/``
and ``<dataset>/onboarding_dynamic/obj_{id:06d}/``, each a BOP scene folder (rgb/ depth/ mask_visib/
scene_camera.json scene_gt.json [scene_gt_info.json]). Only frames with a GT pose of the object can
be a reference (the pose defines the object frame).

Automatic choice (:func:`pick_frame`): among the frames whose mask has >= ``min_mask_px`` pixels
and >= ``min_depth_valid`` of them with depth, the largest

    quality = visible * depth_valid * sqrt(sharpness / max sharpness of the candidates) * border

- visible: scene_gt_info ``visib_fract`` (else the mask's pixel count over the folder's largest);
- depth_valid: the fraction of mask pixels with a depth measurement;
- sharpness: variance of the Laplacian of the grey image over the (eroded) mask (Pech-Pacheco et
  al. 2000, "Diatom autofocusing in brightfield microscopy", the usual focus measure);
- border: 0.5 when the mask touches the image border (the object may be cut), else 1;
ties: the lowest (folder, im_id). A user-named frame (``FOLDER_NAME:IM_ID`` or ``IM_ID``) is checked
and taken as it is.

The chosen frames can be written as single-frame folders in the ``linemod_real`` layout
(obj_{id:06d}/rgb.png depth.png mask.png frame.json), which ``bop-oneviewall run --references
FOLDER`` reads today: ``python -m bop_toolkit_adapter.references.onboarding --dataset minih3 --bop-path DIR
--out work_dirs/refs``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bop_oneviewall.io import atomic_write_bytes, atomic_write_json

from ..errors import BopInputError
from ..formats.dataset import BopDataset, Scene
from .frames import ReferenceFrame, orthonormalize

KINDS = ("onboarding_static", "onboarding_dynamic")
MIN_MASK_PX = 100
MIN_DEPTH_VALID = 0.5


class OnboardingFolder(Scene):
    """One onboarding folder, read with :class:`~.dataset.Scene`'s readers (its name is not a scene id)."""

    def __init__(self, folder: Path, obj_id: int):  # noqa: D107 - Scene's readers only need .dir
        self.dir = Path(folder)
        self.scene_id = -1
        self.obj_id = int(obj_id)
        if not self.dir.is_dir():
            raise BopInputError("onboarding folder not found", self.dir)


def onboarding_folders(dataset: BopDataset, kinds=KINDS) -> dict[int, list[Path]]:
    """{obj_id: [folder, ...]} of the dataset's onboarding folders (static first, then dynamic, by name)."""
    out: dict[int, list[Path]] = {}
    for kind in kinds:
        base = dataset.root / kind
        for p in sorted(base.iterdir()) if base.is_dir() else []:
            parts = p.name.split("_")
            if p.is_dir() and len(parts) >= 2 and parts[0] == "obj" and parts[1].isdigit():
                out.setdefault(int(parts[1]), []).append(p)
    return out


@dataclass
class FrameQuality:
    """The measures of one candidate frame (see the module docstring)."""

    folder: str
    im_id: int
    gt_id: int
    mask_px: int
    visible: float
    depth_valid: float
    sharpness: float
    touches_border: bool
    quality: float = 0.0


def _sharpness(rgb: np.ndarray, mask: np.ndarray) -> float:
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float64)
    lap = cv2.Laplacian(grey, cv2.CV_64F, ksize=3)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    sel = inner if inner.sum() >= 20 else mask
    return float(lap[sel].var()) if sel.any() else 0.0


def measure_frames(folder: OnboardingFolder) -> list[FrameQuality]:
    """Measures of every frame of ``folder`` with a GT pose of its object (quality not yet set)."""
    out = []
    for im_id in sorted(folder.gt):
        gts = [g for g in folder.gt[im_id] if g.obj_id == folder.obj_id]
        if not gts:
            continue
        g = gts[0]
        mask = folder.mask_visib(im_id, g.gt_id)
        n = int(mask.sum())
        depth = folder.depth_mm(im_id)
        valid = float((mask & (depth > 0)).sum()) / n if n else 0.0
        border = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
        vis = g.visib_fract if g.visib_fract is not None else -1.0
        out.append(
            FrameQuality(
                folder.dir.name,
                int(im_id),
                g.gt_id,
                n,
                vis,
                valid,
                _sharpness(folder.rgb(im_id), mask) if n else 0.0,
                border,
            )
        )
    if out and any(q.visible < 0 for q in out):  # no scene_gt_info: relative mask size
        biggest = max(q.mask_px for q in out) or 1
        for q in out:
            q.visible = q.mask_px / biggest
    return out


def rank_frames(
    cands: list[FrameQuality], min_mask_px: int = MIN_MASK_PX, min_depth_valid: float = MIN_DEPTH_VALID
) -> list[FrameQuality]:
    """The usable candidates, best first, with ``quality`` set (see the module docstring)."""
    ok = [q for q in cands if q.mask_px >= min_mask_px and q.depth_valid >= min_depth_valid]
    top = max([q.sharpness for q in ok] + [1e-12])
    for q in ok:
        q.quality = (
            q.visible * q.depth_valid * math.sqrt(max(q.sharpness, 0.0) / top) * (0.5 if q.touches_border else 1.0)
        )
    return sorted(ok, key=lambda q: (-q.quality, q.folder, q.im_id))


def _frame(folder: OnboardingFolder, q: FrameQuality, dataset: BopDataset) -> ReferenceFrame:
    g = folder.gt[q.im_id][q.gt_id]
    frame = ReferenceFrame(
        folder.obj_id,
        folder.rgb(q.im_id),
        folder.depth_mm(q.im_id),
        folder.mask_visib(q.im_id, q.gt_id),
        folder.K(q.im_id),
        orthonormalize(g.R),
        np.asarray(g.t, np.float64),
        source=f"onboarding:{dataset.name}/{folder.dir.parent.name}/{folder.dir.name}/{q.im_id:06d}",
        info={
            "folder": folder.dir.name,
            "im_id": q.im_id,
            "gt_id": q.gt_id,
            "quality": q.quality,
            "visible": q.visible,
            "depth_valid": q.depth_valid,
            "sharpness": q.sharpness,
        },
    )
    if frame.n_valid < 10:
        raise BopInputError(f"frame {q.im_id}: {frame.n_valid} mask pixels with depth (needs >= 10)", folder.dir)
    return frame


def pick_frame(dataset: BopDataset, obj_id: int, frame: str | int | None = None) -> ReferenceFrame:
    """The reference frame of ``obj_id`` from its onboarding folders: the best by quality, or the
    named ``frame`` (``IM_ID`` in the first folder, or ``FOLDER_NAME:IM_ID``)."""
    folders = onboarding_folders(dataset).get(int(obj_id))
    if not folders:
        raise BopInputError(
            f"no onboarding folder of object {obj_id} (expected "
            f"onboarding_static/obj_{int(obj_id):06d}_up/ or onboarding_dynamic/obj_{int(obj_id):06d}/)",
            dataset.root,
        )
    if frame is not None:
        name, _, im = str(frame).rpartition(":")
        path = next((p for p in folders if p.name == name), None) if name else folders[0]
        if path is None or not im.isdigit():
            raise BopInputError(
                f"object {obj_id}: frame {frame!r} is not FOLDER:IM_ID of {', '.join(p.name for p in folders)}",
                dataset.root,
            )
        f = OnboardingFolder(path, obj_id)
        q = next((c for c in measure_frames(f) if c.im_id == int(im)), None)
        if q is None:
            raise BopInputError(f"frame {im} has no GT pose of object {obj_id}", path / "scene_gt.json")
        return _frame(f, q, dataset)
    cands = [(OnboardingFolder(p, obj_id), q) for p in folders for q in measure_frames(OnboardingFolder(p, obj_id))]
    ranked = rank_frames([q for _, q in cands])
    if not ranked:
        raise BopInputError(
            f"object {obj_id}: no onboarding frame with a pose, >= {MIN_MASK_PX} mask pixels and "
            f">= {MIN_DEPTH_VALID:.0%} valid depth",
            folders[0],
        )
    best = ranked[0]
    folder = next(f for f, q in cands if q is best)
    return _frame(folder, best, dataset)


def export_single_frame(frame: ReferenceFrame, folder) -> Path:
    """Write ``frame`` as a single-frame reference folder (the linemod_real layout that
    ``--references FOLDER`` reads): rgb.png, depth.png (uint16 mm, depth_scale 1), mask.png, frame.json."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, img in (
        ("rgb.png", frame.rgb[..., ::-1]),
        ("mask.png", frame.mask.astype(np.uint8) * 255),
        ("depth.png", np.clip(np.round(frame.depth_mm), 0, 65535).astype(np.uint16)),
    ):
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
        if not ok:
            raise OSError(f"cannot encode {folder / name}")
        atomic_write_bytes(folder / name, buf.tobytes())
    atomic_write_json(
        folder / "frame.json",
        {
            "obj_id": frame.obj_id,
            "cam_K": np.asarray(frame.K, float).reshape(-1).tolist(),
            "depth_scale": 1.0,
            "cam_R_m2c": np.asarray(frame.R_m2c, float).reshape(-1).tolist(),
            "cam_t_m2c": np.asarray(frame.t_m2c, float).reshape(-1).tolist(),
            "source": frame.source,
        },
    )
    return folder


def export_references(dataset: BopDataset, out_dir, frames: dict[int, str] | None = None) -> dict[int, dict]:
    """Pick (or take the named) frame of every object with onboarding folders and export it to
    ``out_dir/obj_{id:06d}/``; writes ``out_dir/picks.json`` and returns {obj_id: frame info}."""
    frames = frames or {}
    picks = {}
    for obj_id in sorted(onboarding_folders(dataset)):
        f = pick_frame(dataset, obj_id, frames.get(obj_id))
        export_single_frame(f, Path(out_dir) / f"obj_{obj_id:06d}")
        picks[obj_id] = {"source": f.source, **f.info}
    atomic_write_json(Path(out_dir) / "picks.json", {str(k): v for k, v in picks.items()})
    return picks


def main(argv: list[str] | None = None) -> int:
    """The command: ``python -m bop_toolkit_adapter.references.onboarding --dataset D --bop-path P --out DIR``
    ``[--frame OBJ=FOLDER:IM]``."""
    ap = argparse.ArgumentParser(prog="onboarding", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--bop-path", default=None)
    ap.add_argument("--out", required=True, metavar="DIR", help="folder for obj_{id:06d}/ single frames")
    ap.add_argument(
        "--frame",
        action="append",
        default=[],
        metavar="OBJ=[FOLDER:]IM_ID",
        help="use this frame for object OBJ instead of the automatic choice",
    )
    args = ap.parse_args(argv)
    try:
        named = {}
        for item in args.frame:
            obj, _, spec = item.partition("=")
            if not obj.isdigit() or not spec:
                raise BopInputError(f"--frame {item!r}: expected OBJ=[FOLDER:]IM_ID")
            named[int(obj)] = spec
        ds = BopDataset(args.dataset, args.bop_path, split="test")
        picks = export_references(ds, args.out, named)
    except BopInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for o, p in picks.items():
        print(f"object {o}: {p['source']} (quality {p['quality']:.3f})")
    print(f"wrote {args.out}/obj_*/ and picks.json; use --references {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
