"""Reference frames for OneViewAll: one RGB-D view per object with its pose (which defines the
object frame). Three sources:

(a) **a BOP frame**: an instance of the object in a split of a BOP dataset, named per object in a
    references file, or chosen automatically (the most visible instance -- highest ``visib_fract``,
    then ``px_count_visib`` -- in a split the user names, never an image that is being evaluated);
(b) **an external single frame** in the BOP-style layout of ``../shared/data/references/linemod_real``::

        <folder>/obj_{id:06d}/rgb.png      H x W x 3 uint8
                             depth.png    H x W uint16, x depth_scale = mm (0 = invalid)
                             mask.png     H x W, > 0 = object
                             frame.json   cam_K (9, row-major), depth_scale, cam_R_m2c (9, row-major),
                                          cam_t_m2c (3, mm), obj_id (optional, checked)

(c) **a rendered reference** from the CAD model at a fixed, documented viewpoint (see
    :func:`rendered_frame`).

A :class:`ReferenceFrame` holds the raw arrays (units: mm, pixels; pose object-to-camera);
:meth:`ReferenceFrame.to_reference` turns it into the method's ``Reference`` (which cleans the
points, estimates the size and runs the symmetry self-check). :class:`ReferenceProvider` resolves
the ``--references SPEC`` of ``bop-oneviewall run`` and caches one reference per object.

References file format (JSON), keys are object ids::

    {"1": {"split": "train", "scene_id": 1, "im_id": 0, "gt_id": 0},   # a BOP frame (gt_id optional:
     "5": {"folder": "path/to/obj_000005"},                             #   default = the most visible
     "6": "rendered"}                                                   #   instance of the object)

Relative folders are resolved against the file's own folder.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from .dataset import BopDataset, read_image
from .errors import BopInputError
from .submission import ORTHONORMAL_TOL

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
        from bop_oneviewall.reference import Reference

        return Reference.from_rgbd(self.rgb, self.depth_mm, self.mask, self.K, orthonormalize(self.R_m2c),
                                   self.t_m2c, obj_id=self.obj_id, **kwargs)


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` (3,3) (SVD). BOP GT rotations (e.g. LM-O) deviate from
    orthonormal by up to ~0.01; the reference pose must be a rotation."""
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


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
        raise BopInputError(f"cam_R_m2c is not a rotation (max |R^T R - I| = {dev:.3g} > {ORTHONORMAL_TOL}, the "
                            f"tolerance of the results check)", where)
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
    frame = ReferenceFrame(oid, rgb, depth_mm, mask > 0, K, R, t, source=f"external:{folder}",
                           info={k: meta[k] for k in ("source",) if k in meta})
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
        int(obj_id), scene.rgb(im_id), scene.depth_mm(im_id), scene.mask_visib(im_id, gt.gt_id), scene.K(im_id),
        np.asarray(gt.R, np.float64), np.asarray(gt.t, np.float64),
        source=f"bop:{dataset.name}/{dataset.split_name}/{int(scene_id):06d}/{int(im_id):06d}#{gt.gt_id}",
        info={"split": dataset.split_name, "scene_id": int(scene_id), "im_id": int(im_id), "gt_id": gt.gt_id,
              "visib_fract": gt.visib_fract})
    return _check_frame(frame, scene.dir / f"{int(im_id):06d} (object {obj_id})")


def select_bop_frames(dataset: BopDataset, obj_ids: Iterable[int],
                      exclude: Iterable[tuple[int, int]] = ()) -> dict[int, tuple[int, int, int]]:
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
                key = (g.visib_fract if g.visib_fract is not None else -1.0, g.px_count_visib or 0,
                       -scene_id, -im_id, -g.gt_id)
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
        raise BopInputError("expected an object {obj_id: {split, scene_id, im_id[, gt_id]} | {folder} | \"rendered\"}",
                            path)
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
            raise BopInputError(f"object {key}: expected an object or \"rendered\"", path)
        if "folder" in d:
            folder = Path(d["folder"])
            if not folder.is_absolute():
                folder = path.parent / folder
            out[obj_id] = {"kind": "folder", "folder": folder}
            continue
        try:
            out[obj_id] = {"kind": "bop", "split": str(d.get("split", "test")), "scene_id": int(d["scene_id"]),
                           "im_id": int(d["im_id"]), "gt_id": int(d["gt_id"]) if d.get("gt_id") is not None else None}
        except (KeyError, TypeError, ValueError):
            raise BopInputError(f"object {key}: needs integer 'scene_id' and 'im_id' (and optional 'split', 'gt_id')",
                                path) from None
    return out


# --------------------------------------------------------------------------------------------
# (c) rendered reference
# --------------------------------------------------------------------------------------------

#: default viewpoint of a rendered reference: camera 40 deg above the object's x-y plane (the
#: object frame's +z is "up" for BOP/LINEMOD models), azimuth 0 (camera on the +x side),
#: image-up = object +z. 40 deg elevation lies inside the upright-pruned view set (z >= 0.35).
RENDER_ELEVATION_DEG = 40.0
RENDER_AZIMUTH_DEG = 0.0


def look_at_pose(center_obj_mm: np.ndarray, elevation_deg: float, azimuth_deg: float,
                 distance_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Model-to-camera pose (R (3,3), t (3,) mm) of a camera at ``distance_mm`` from
    ``center_obj_mm`` (object frame), direction (cos el cos az, cos el sin az, sin el), looking at the
    centre, with the object +z axis pointing up in the image (camera -y)."""
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    cam = np.asarray(center_obj_mm, np.float64) + distance_mm * direction
    z = -direction  # optical axis, object frame
    up = np.array([0.0, 0.0, 1.0])
    y = -(up - np.dot(up, z) * z)
    if np.linalg.norm(y) < 1e-6:  # looking straight down: use object +y as image-up
        up = np.array([0.0, 1.0, 0.0])
        y = -(up - np.dot(up, z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=0)  # rows = camera axes in the object frame
    t = -R @ cam
    return R, t


def rendered_frame(model, obj_id: int, K: np.ndarray, width: int, height: int, *, distance_mm: float,
                   elevation_deg: float = RENDER_ELEVATION_DEG, azimuth_deg: float = RENDER_AZIMUTH_DEG,
                   device=None) -> ReferenceFrame:
    """Render ``model`` (dataset.ObjectModel, mm) with the project renderer at the default
    viewpoint: looking at the centre of the model's bounding box from ``distance_mm``, elevation and
    azimuth as in :func:`look_at_pose`, image width x height with intrinsics ``K`` (the query
    camera's, so a reference at the query's typical distance has the query's size, which
    :func:`rendered_distance_mm` estimates). Pixel convention 0.0 (u = x, OpenCV), as the method's
    back-projection. Colour: vertex colours, else texture, else mid-grey."""
    from bop_oneviewall.render import render_mesh

    v = np.asarray(model.vertices, np.float32)
    center = 0.5 * (v.min(0) + v.max(0))
    R, t = look_at_pose(center, elevation_deg, azimuth_deg, distance_mm)
    kw = {}
    if model.colors is not None:
        kw["vertex_colors"] = np.asarray(model.colors, np.float32)
    elif model.uv is not None and model.texture is not None:
        kw["uv"], kw["texture"] = model.uv, model.texture
    else:
        kw["vertex_colors"] = np.full((len(v), 3), 0.5, np.float32)
    out = render_mesh(v, np.asarray(model.faces), np.asarray(K, np.float32), R[None].astype(np.float32),
                      t[None].astype(np.float32), int(height), int(width), pixel_offset=0.0, **kw,
                      **({"device": device} if device is not None else {}))
    depth = _np(out.depth)[0].astype(np.float32)
    mask = _np(out.mask)[0].astype(bool)
    rgb_f = _np(out.rgb)[0] if out.rgb is not None else np.full(depth.shape + (3,), 0.5, np.float32)
    rgb = np.clip(np.round(rgb_f * 255.0), 0, 255).astype(np.uint8)
    frame = ReferenceFrame(int(obj_id), rgb, depth, mask, np.asarray(K, np.float64), R, t,
                           source=f"rendered:obj{int(obj_id)} el={elevation_deg} az={azimuth_deg} d={distance_mm:.0f}mm",
                           info={"elevation_deg": elevation_deg, "azimuth_deg": azimuth_deg,
                                 "distance_mm": float(distance_mm)})
    return _check_frame(frame, f"rendered reference of object {obj_id}")


def rendered_distance_mm(diameter_mm: float, fx: float, bbox_sizes_px: Iterable[float] = (),
                         default_mm: float | None = None) -> float:
    """Distance at which the rendered reference has about the size of the queries: with the median
    query bounding-box diagonal s (px) of the object's detections, d = fx * diameter / s (the
    diameter spans about the box diagonal), clamped to [2, 30] diameters. Without boxes:
    ``default_mm`` if given, else 7 diameters."""
    sizes = np.asarray([s for s in bbox_sizes_px if s > 0], np.float64)
    if sizes.size == 0:
        return float(default_mm) if default_mm else 7.0 * float(diameter_mm)
    d = fx * float(diameter_mm) / float(np.median(sizes))
    return float(np.clip(d, 2.0 * diameter_mm, 30.0 * diameter_mm))


def _np(x):
    if x is None:
        return None
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# --------------------------------------------------------------------------------------------
# --references SPEC
# --------------------------------------------------------------------------------------------

#: splits searched, in order, by ``--references auto`` (the first that exists is used)
AUTO_SPLITS = ("train", "train_pbr", "train_real", "val")


class ReferenceProvider:
    """Resolves ``--references SPEC`` for a run and caches one frame (and method Reference) per object.

    SPEC: a folder of ``obj_{id:06d}/`` single frames; ``rendered``; a references JSON file;
    ``auto`` (most visible instance in ``ref_split``, default the first existing of AUTO_SPLITS, else the
    evaluated split minus the evaluated images); ``auto:SPLIT``.

    ``get_frame(obj_id)`` -> ReferenceFrame or None (None = no reference for this object, the reason in
    ``missing[obj_id]``); bad reference files raise BopInputError from the loaders, which the run
    reports as a skip.
    """

    def __init__(self, spec: str, dataset: BopDataset, *, exclude_images: Iterable[tuple[int, int]] = (),
                 ref_split: str | None = None, bbox_sizes_px: dict[int, list[float]] | None = None,
                 render_distance_mm: float | None = None, device=None):
        self.spec = str(spec)
        self.dataset = dataset
        self.exclude = {(int(s), int(i)) for s, i in exclude_images}
        self.bbox_sizes_px = bbox_sizes_px or {}
        self.render_distance_mm = render_distance_mm
        self.device = device
        self.missing: dict[int, str] = {}
        self._frames: dict[int, ReferenceFrame | None] = {}
        self._errors: dict[int, BopInputError] = {}
        self._refs: dict[tuple, object] = {}
        self._auto_choice: dict[int, tuple[int, int, int]] | None = None
        self.entries: dict[int, dict] | None = None
        self.folders: dict[int, Path] | None = None
        self.kind: str
        if self.spec == "rendered":
            self.kind = "rendered"
        elif self.spec == "auto" or self.spec.startswith("auto:"):
            self.kind = "auto"
            self.ref_split = ref_split or (self.spec[5:] if self.spec.startswith("auto:") else None)
        else:
            p = Path(self.spec)
            if p.is_dir():
                self.kind = "folder"
                self.folders = external_folder_objects(p)
            elif p.is_file():
                self.kind = "file"
                self.entries = read_references_file(p)
            else:
                raise BopInputError("--references: not a folder, a file, 'rendered' or 'auto'", p)
        self._split_datasets: dict[str, BopDataset] = {}

    # ---- helpers -----------------------------------------------------------------------------
    def _split_dataset(self, split: str) -> BopDataset:
        if split == self.dataset.split_name or split == self.dataset.split:
            return self.dataset
        if split not in self._split_datasets:
            ds = BopDataset(self.dataset.name, self.dataset.bop_path, split=split)
            if not ds.split_dir.is_dir():
                raise BopInputError(f"reference split '{split}' not found", ds.split_dir)
            self._split_datasets[split] = ds
        return self._split_datasets[split]

    def auto_split(self) -> str:
        """The split ``auto`` takes its frames from."""
        if getattr(self, "ref_split", None):
            return self.ref_split
        for s in AUTO_SPLITS:
            if (self.dataset.root / s).is_dir():
                return s
        return self.dataset.split_name

    def describe(self) -> str:
        if self.kind == "auto":
            s = self.auto_split()
            extra = " (evaluated images excluded)" if self._split_dataset(s) is self.dataset else ""
            return f"auto: most visible instance in split '{s}'{extra}"
        return f"{self.kind}: {self.spec}"

    def _rendered(self, obj_id: int) -> ReferenceFrame:
        ds = self.dataset
        info = ds.models_info.get(int(obj_id))
        if info is None:
            raise BopInputError(f"object {obj_id} not in models_info.json", ds.models_dir(True) / "models_info.json")
        model = ds.model(obj_id)
        K = _dataset_K(ds)
        w, h = ds.params.im_size
        d = rendered_distance_mm(info.diameter, K[0, 0], self.bbox_sizes_px.get(int(obj_id), ()),
                                 self.render_distance_mm)
        return rendered_frame(model, obj_id, K, w, h, distance_mm=d, device=self.device)

    def _auto(self, obj_id: int) -> ReferenceFrame | None:
        ds = self._split_dataset(self.auto_split())
        if self._auto_choice is None:
            excl = self.exclude if ds is self.dataset else set()
            self._auto_choice = select_bop_frames(ds, ds.params.obj_ids, excl)
        choice = self._auto_choice.get(int(obj_id))
        if choice is None:
            self.missing[int(obj_id)] = f"no instance of object {obj_id} in split '{ds.split_name}'" + (
                " outside the evaluated images" if ds is self.dataset else "")
            return None
        return bop_frame(ds, *choice[:2], obj_id, choice[2])

    # ---- public ------------------------------------------------------------------------------
    def get_frame(self, obj_id: int) -> ReferenceFrame | None:
        obj_id = int(obj_id)
        if obj_id in self._errors:  # a bad reference costs its object, and is read once
            raise self._errors[obj_id]
        if obj_id in self._frames:
            return self._frames[obj_id]
        try:
            frame = self._load_frame(obj_id)
        except BopInputError as exc:
            self._errors[obj_id] = exc
            raise
        self._frames[obj_id] = frame
        return frame

    def _load_frame(self, obj_id: int) -> ReferenceFrame | None:
        frame = None
        if self.kind == "rendered":
            frame = self._rendered(obj_id)
        elif self.kind == "auto":
            frame = self._auto(obj_id)
        elif self.kind == "folder":
            folder = self.folders.get(obj_id)
            if folder is None:
                self.missing[obj_id] = f"no obj_{obj_id:06d}/ in {self.spec}"
            else:
                frame = load_single_frame(folder, obj_id)
        else:
            e = self.entries.get(obj_id)
            if e is None:
                self.missing[obj_id] = f"object {obj_id} not in references file {self.spec}"
            elif e["kind"] == "rendered":
                frame = self._rendered(obj_id)
            elif e["kind"] == "folder":
                frame = load_single_frame(e["folder"], obj_id)
            else:
                ds = self._split_dataset(e["split"])
                if ds is self.dataset and (e["scene_id"], e["im_id"]) in self.exclude:
                    raise BopInputError(f"object {obj_id}: reference image {e['scene_id']}/{e['im_id']} is one of the "
                                        f"evaluated images", self.spec)
                frame = bop_frame(ds, e["scene_id"], e["im_id"], obj_id, e["gt_id"])
        return frame

    def get(self, obj_id: int, **kwargs):
        """The method's Reference for ``obj_id`` (cached per object and kwargs), or None."""
        key = (int(obj_id), tuple(sorted(kwargs.items())))
        if key not in self._refs:
            frame = self.get_frame(obj_id)
            if frame is not None and self.device is not None:
                kwargs = {"device": self.device, **kwargs}
            try:
                self._refs[key] = None if frame is None else frame.to_reference(**kwargs)
            except BopInputError as exc:
                self._errors[int(obj_id)] = BopInputError(f"{frame.source}: {exc}")
                raise self._errors[int(obj_id)] from None
        return self._refs[key]


def _dataset_K(ds: BopDataset) -> np.ndarray:
    """The dataset camera's K (camera.json; fallback: the first image's K of the split)."""
    path = ds.root / "camera.json"
    if path.is_file():
        d = json.loads(path.read_text())
        if all(k in d for k in ("fx", "fy", "cx", "cy")):
            return np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], np.float64)
    scene = ds.scene(ds.scene_ids[0])
    return scene.K(scene.im_ids[0])
