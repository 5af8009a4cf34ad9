"""Reference frames and their readers: a :class:`ReferenceFrame` (one RGB-D view of an object with
its object-to-camera pose, mm) read from an external single-frame folder (the layout of
``../shared/data/references/linemod_real``, see bop_toolkit_adapter.references.provider), from an instance
of a BOP split (:func:`bop_frame`, the most visible one by :func:`select_bop_frames`), or named per
object in a references JSON file (:func:`read_references_file`). Every frame passes the same checks
(:func:`_check_frame`); errors name the file or folder."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from bop_oneviewall import geometry
from bop_oneviewall.reference import Reference

from ..errors import BopInputError
from ..formats.dataset import BopDataset, read_image
from ..formats.submission import ORTHONORMAL_TOL

# --------------------------------------------------------------------------------------------
# The frame
# --------------------------------------------------------------------------------------------


@dataclass
class ReferenceFrame:
    """One reference view of object ``obj_id``.

    rgb (H,W,3) uint8; depth_mm (H,W) float32 (0 = no measurement); mask (H,W) bool;
    K (3,3) float64 (OpenCV convention, u = fx X/Z + cx); R_m2c (3,3), t_m2c (3,) mm: the object's
    pose in this camera. ``source`` says where it came from (for logs and run reports).
    """

    obj_id: int
    rgb: np.ndarray
    depth_mm: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    source: str = ""
    info: dict = field(default_factory=dict)

    @property
    def n_valid(self) -> int:
        """Number of mask pixels with a depth measurement."""
        return int(np.count_nonzero(self.mask & (self.depth_mm > 0)))

    def points_obj_mm(self) -> np.ndarray:
        """(P,3) object-frame points (mm) of the valid mask pixels: X_obj = R^T (X_cam - t)."""
        v, u = np.nonzero(self.mask & (self.depth_mm > 0))
        z = self.depth_mm[v, u].astype(np.float64)
        x = (u - self.K[0, 2]) * z / self.K[0, 0]
        y = (v - self.K[1, 2]) * z / self.K[1, 1]
        pc = np.stack([x, y, z], axis=1)
        return (pc - self.t_m2c[None]) @ self.R_m2c

    def to_reference(self, **kwargs):
        """The method's ``Reference`` (bop_oneviewall.reference.Reference.from_rgbd)."""
        return Reference.from_rgbd(
            self.rgb,
            self.depth_mm,
            self.mask,
            self.K,
            orthonormalize(self.R_m2c),
            self.t_m2c,
            obj_id=self.obj_id,
            **kwargs,
        )


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` (3,3) as float64 numpy: bop_oneviewall.geometry.orthonormalize
    (SVD, det +1) in float64. BOP GT rotations (e.g. LM-O) deviate from orthonormal by up to ~0.01;
    the reference pose must be a rotation."""
    return geometry.orthonormalize(torch.as_tensor(np.asarray(R, np.float64))).numpy()


def _check_frame(frame: ReferenceFrame, where) -> ReferenceFrame:
    """Shape / content checks shared by all sources; errors name ``where`` (a file or folder)."""
    h, w = frame.depth_mm.shape[:2]
    if frame.rgb.shape[:2] != (h, w):
        raise BopInputError(f"rgb is {frame.rgb.shape[1]}x{frame.rgb.shape[0]} but depth is {w}x{h}", where)
    if frame.mask.shape[:2] != (h, w):
        raise BopInputError(f"mask is {frame.mask.shape[1]}x{frame.mask.shape[0]} but depth is {w}x{h}", where)
    if not frame.mask.any():
        raise BopInputError("reference mask is empty", where)
    if frame.n_valid < 10:
        raise BopInputError(f"reference has {frame.n_valid} mask pixels with valid depth (needs >= 10)", where)
    R = np.asarray(frame.R_m2c, np.float64)
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    if dev > ORTHONORMAL_TOL:  # the CSV checker's tolerance: a sheared matrix is refused, not projected
        raise BopInputError(
            f"cam_R_m2c is not a rotation (max |R^T R - I| = {dev:.3g} > {ORTHONORMAL_TOL}, the "
            f"tolerance of the results check)",
            where,
        )
    if np.linalg.det(R) < 0:
        raise BopInputError(f"cam_R_m2c is a reflection (det = {np.linalg.det(R):.3g}), not a rotation", where)
    if frame.t_m2c[2] <= 0:
        raise BopInputError("cam_t_m2c puts the object behind the camera (z <= 0)", where)
    return frame


def _floats(d: dict, key: str, n: int, path: Path) -> np.ndarray:
    if key not in d:
        raise BopInputError(f"missing field '{key}'", path)
    try:
        a = np.asarray(d[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BopInputError(f"field '{key}' must be a list of {n} numbers", path) from None
    if a.size != n:
        raise BopInputError(f"field '{key}' has {a.size} numbers, expected {n}", path)
    if not np.all(np.isfinite(a)):
        raise BopInputError(f"field '{key}' has NaN or inf", path)
    return a


# --------------------------------------------------------------------------------------------
# (b) external single frame
# --------------------------------------------------------------------------------------------


def load_single_frame(folder: str | Path, obj_id: int | None = None) -> ReferenceFrame:
    """Read ``folder/{rgb,depth,mask}.png`` + ``frame.json`` (layout in the module docstring).
    ``obj_id`` (if given) must agree with frame.json's ``obj_id`` (when present)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise BopInputError("reference folder not found", folder)
    meta_path = folder / "frame.json"
    if not meta_path.is_file():
        raise BopInputError("reference frame.json not found", meta_path)
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise BopInputError(f"invalid JSON ({exc.msg})", meta_path, exc.lineno) from None
    if not isinstance(meta, dict):
        raise BopInputError("expected a JSON object", meta_path)
    K = _floats(meta, "cam_K", 9, meta_path).reshape(3, 3)
    R = _floats(meta, "cam_R_m2c", 9, meta_path).reshape(3, 3)
    t = _floats(meta, "cam_t_m2c", 3, meta_path)
    if "depth_scale" not in meta:  # no silent 1.0: BOP frames are often stored at 0.1 mm
        raise BopInputError("missing field 'depth_scale' (mm per depth-image unit, e.g. 0.1 or 1.0)", meta_path)
    try:
        scale = float(meta["depth_scale"])
    except (TypeError, ValueError):
        raise BopInputError("field 'depth_scale' must be a number", meta_path) from None
    if not (math.isfinite(scale) and scale > 0):
        raise BopInputError("field 'depth_scale' must be > 0", meta_path)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BopInputError("field 'cam_K' needs positive fx, fy", meta_path)
    file_obj = meta.get("obj_id")
    if file_obj is not None:
        try:
            file_obj = int(file_obj)
        except (TypeError, ValueError):
            raise BopInputError("field 'obj_id' must be an integer", meta_path) from None
        if obj_id is not None and int(obj_id) != file_obj:
            raise BopInputError(f"field 'obj_id' is {file_obj} but the folder is for object {obj_id}", meta_path)
    oid = int(obj_id) if obj_id is not None else file_obj
    if oid is None:
        raise BopInputError("no object id: name the folder obj_XXXXXX or set 'obj_id'", meta_path)

    rgb = read_image(folder / "rgb.png")
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, axis=2)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise BopInputError("rgb must have 3 channels", folder / "rgb.png")
    rgb = np.ascontiguousarray(rgb[..., :3]).astype(np.uint8)
    depth = read_image(folder / "depth.png")
    if depth.ndim != 2:
        raise BopInputError("depth must have one channel", folder / "depth.png")
    depth_mm = depth.astype(np.float32) * np.float32(scale)
    mask = read_image(folder / "mask.png")
    if mask.ndim == 3:
        mask = mask[..., 0]
    frame = ReferenceFrame(
        oid,
        rgb,
        depth_mm,
        mask > 0,
        K,
        R,
        t,
        source=f"external:{folder}",
        info={k: meta[k] for k in ("source",) if k in meta},
    )
    return _check_frame(frame, folder)


def external_folder_objects(root: str | Path) -> dict[int, Path]:
    """{obj_id: folder} of the ``obj_{id:06d}/`` sub-folders of ``root``."""
    root = Path(root)
    out = {}
    for p in sorted(root.iterdir()):
        if p.is_dir() and p.name.startswith("obj_") and p.name[4:].isdigit():
            out[int(p.name[4:])] = p
    if not out:
        raise BopInputError("no obj_XXXXXX/ reference folders in it", root)
    return out


# --------------------------------------------------------------------------------------------
# (a) a BOP frame
# --------------------------------------------------------------------------------------------


def bop_frame(dataset: BopDataset, scene_id: int, im_id: int, obj_id: int, gt_id: int | None = None) -> ReferenceFrame:
    """The GT instance ``gt_id`` of ``obj_id`` in image (scene_id, im_id) of ``dataset``'s split, with
    its visible mask (mask_visib) and GT pose. ``gt_id`` None = the most visible instance of obj_id
    in the image."""
    scene = dataset.scene(scene_id)
    gts = scene.gt.get(int(im_id))
    where = scene.dir / "scene_gt.json"
    if gts is None:
        raise BopInputError(f"image {im_id} has no ground truth (a reference frame needs the object's pose)", where)
    if gt_id is None:
        cands = [g for g in gts if g.obj_id == int(obj_id)]
        if not cands:
            raise BopInputError(f"object {obj_id} is not in image {im_id}", where)
        gt = max(cands, key=lambda g: (g.visib_fract or 0.0, g.px_count_visib or 0, -g.gt_id))
    else:
        if not 0 <= int(gt_id) < len(gts):
            raise BopInputError(f"image {im_id} has no instance gt_id={gt_id}", where)
        gt = gts[int(gt_id)]
        if gt.obj_id != int(obj_id):
            raise BopInputError(f"image {im_id} instance {gt_id} is object {gt.obj_id}, not {obj_id}", where)
    frame = ReferenceFrame(
        int(obj_id),
        scene.rgb(im_id),
        scene.depth_mm(im_id),
        scene.mask_visib(im_id, gt.gt_id),
        scene.K(im_id),
        np.asarray(gt.R, np.float64),
        np.asarray(gt.t, np.float64),
        source=f"bop:{dataset.name}/{dataset.split_name}/{int(scene_id):06d}/{int(im_id):06d}#{gt.gt_id}",
        info={
            "split": dataset.split_name,
            "scene_id": int(scene_id),
            "im_id": int(im_id),
            "gt_id": gt.gt_id,
            "visib_fract": gt.visib_fract,
        },
    )
    return _check_frame(frame, scene.dir / f"{int(im_id):06d} (object {obj_id})")


def select_bop_frames(
    dataset: BopDataset, obj_ids: Iterable[int], exclude: Iterable[tuple[int, int]] = ()
) -> dict[int, tuple[int, int, int]]:
    """Automatic choice: for each object the most visible GT instance in ``dataset``'s split
    (highest visib_fract, then px_count_visib; ties: lowest scene, image, gt_id), skipping the
    images ``exclude`` = {(scene_id, im_id)} (those being evaluated). Returns
    {obj_id: (scene_id, im_id, gt_id)}; objects with no candidate are absent."""
    excl = {(int(s), int(i)) for s, i in exclude}
    wanted = {int(o) for o in obj_ids}
    best: dict[int, tuple] = {}
    for scene_id in dataset.scene_ids:
        scene = dataset.scene(scene_id)
        for im_id, gts in scene.gt.items():
            if (scene_id, im_id) in excl:
                continue
            for g in gts:
                if g.obj_id not in wanted:
                    continue
                key = (
                    g.visib_fract if g.visib_fract is not None else -1.0,
                    g.px_count_visib or 0,
                    -scene_id,
                    -im_id,
                    -g.gt_id,
                )
                if g.obj_id not in best or key > best[g.obj_id][0]:
                    best[g.obj_id] = (key, (scene_id, im_id, g.gt_id))
    return {o: v[1] for o, v in sorted(best.items())}


def read_references_file(path: str | Path) -> dict[int, dict]:
    """Parse a references file (format in the module docstring) into {obj_id: entry} where entry
    is {"kind": "bop", "split", "scene_id", "im_id", "gt_id"|None} | {"kind": "folder", "folder": Path}
    | {"kind": "rendered"}."""
    path = Path(path)
    if not path.is_file():
        raise BopInputError("references file not found", path)
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BopInputError(f"invalid JSON ({exc.msg})", path, exc.lineno) from None
    if not isinstance(raw, dict):
        raise BopInputError(
            'expected an object {obj_id: {split, scene_id, im_id[, gt_id]} | {folder} | "rendered"}', path
        )
    out = {}
    for key, d in raw.items():
        try:
            obj_id = int(key)
        except ValueError:
            raise BopInputError(f"key '{key}' is not an object id", path) from None
        if d == "rendered" or (isinstance(d, dict) and d.get("rendered")):
            out[obj_id] = {"kind": "rendered"}
            continue
        if not isinstance(d, dict):
            raise BopInputError(f'object {key}: expected an object or "rendered"', path)
        if "folder" in d:
            folder = Path(d["folder"])
            if not folder.is_absolute():
                folder = path.parent / folder
            out[obj_id] = {"kind": "folder", "folder": folder}
            continue
        try:
            out[obj_id] = {
                "kind": "bop",
                "split": str(d.get("split", "test")),
                "scene_id": int(d["scene_id"]),
                "im_id": int(d["im_id"]),
                "gt_id": int(d["gt_id"]) if d.get("gt_id") is not None else None,
            }
        except (KeyError, TypeError, ValueError):
            raise BopInputError(
                f"object {key}: needs integer 'scene_id' and 'im_id' (and optional 'split', 'gt_id')", path
            ) from None
    return out
