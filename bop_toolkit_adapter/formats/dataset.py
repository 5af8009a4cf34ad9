"""BOP dataset reader for the standard scene-wise layout.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    <root>/<dataset>/
        camera.json
        models/ models_eval/         obj_{id:06d}.ply (mm) + models_info.json
        test_targets_bop19.json
        <split>/<scene:06d>/
            scene_camera.json         {im_id: {cam_K (row-major 3x3), depth_scale, ...}}
            scene_gt.json             {im_id: [{obj_id, cam_R_m2c (row-major), cam_t_m2c (mm)}, ...]}
            scene_gt_info.json        {im_id: [{visib_fract, bbox_obj, bbox_visib, px_count_*}, ...]}
            rgb/ | gray/              {im_id:06d}.png | .jpg | .tif
            depth/                    {im_id:06d}.png (uint16; x depth_scale = mm)
            mask/ mask_visib/         {im_id:06d}_{gt_id:06d}.png

Units: millimetres and pixels, as BOP. Poses are model-to-camera (``cam_R_m2c``, ``cam_t_m2c``).
Every read error names the file (and the field) that is wrong.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import cache, cached_property
from pathlib import Path

import numpy as np

from ..errors import BopInputError
from .bop_files import as_matrix, read_image, read_json  # noqa: F401  (read_image re-exported)
from .dataset_catalog import DATASET_PARAMS, DatasetParams, suggest_name, unsupported_reason  # noqa: F401
from .models import ModelInfo, ObjectModel, load_model_cached, load_ply, read_models_info  # noqa: F401

# ---------------------------------------------------------------------------------------------
# Per-dataset parameters: every dataset the BOP toolkit knows (dataset_catalog.py, as data).
# ---------------------------------------------------------------------------------------------


def _params_from_json(name: str, d: dict) -> DatasetParams:
    kw = {}
    if "vsd_delta_mm" in d:
        kw["vsd_delta_mm"] = float(d["vsd_delta_mm"])
    if "symmetric_obj_ids" in d:
        kw["symmetric_obj_ids"] = tuple(int(i) for i in d["symmetric_obj_ids"])
    if d.get("depth_range_mm") is not None:
        lo, hi = d["depth_range_mm"]
        kw["depth_range_mm"] = (float(lo), float(hi))
    for key in ("test_split_type", "modality", "image_ext", "depth_ext", "camera_file"):
        if key in d:
            v = d[key]
            if v is not None and not isinstance(v, str):
                raise TypeError(f"'{key}' must be a string or null")
            kw[key] = v
    if "test_gt_public" in d:
        kw["test_gt_public"] = bool(d["test_gt_public"])
    if kw.get("modality", "rgb") not in ("rgb", "gray"):
        raise ValueError(f"'modality' must be 'rgb' or 'gray', got {kw['modality']!r}")
    return DatasetParams(
        name=name,
        obj_ids=tuple(int(i) for i in d["obj_ids"]),
        im_size=(int(d["im_size"][0]), int(d["im_size"][1])),
        **kw,
    )


def dataset_params(name: str, root: Path | None = None) -> DatasetParams:
    """Parameters of a named dataset (every name the BOP toolkit knows, :mod:`.dataset_catalog`).
    Unknown names (e.g. a generated mini-split) are read from ``<root>/dataset_params.json`` when it
    exists: {obj_ids, im_size (width, height)} and optionally vsd_delta_mm, symmetric_obj_ids,
    test_split_type, depth_range_mm, modality (rgb | gray), image_ext, depth_ext, camera_file,
    test_gt_public (other keys are ignored)."""
    if name in DATASET_PARAMS:
        return DATASET_PARAMS[name]
    if root is not None:
        path = Path(root) / "dataset_params.json"
        if path.is_file():
            d = read_json(path)
            try:
                return _params_from_json(name, d)
            except (KeyError, TypeError, ValueError, IndexError) as exc:
                raise BopInputError(f"bad dataset parameters ({exc!r})", path) from None
    known = ", ".join(sorted(DATASET_PARAMS))
    hint = suggest_name(name)
    hint = f"; did you mean '{hint}'?" if hint else ""
    raise BopInputError(
        f"unknown dataset '{name}' (known: {known}; a custom dataset needs dataset_params.json in its root){hint}"
    )


# ---------------------------------------------------------------------------------------------
# Small file helpers
# ---------------------------------------------------------------------------------------------
def resolve_bop_path(bop_path: str | os.PathLike | None) -> Path:
    """Dataset root: the ``--bop-path`` argument, else the toolkit's ``BOP_PATH`` variable."""
    if bop_path is None or str(bop_path) == "":
        env = os.environ.get("BOP_PATH")
        if not env:
            raise BopInputError(
                "no dataset root: pass --bop-path DIR or set BOP_PATH (the folder that holds <dataset>/)"
            )
        bop_path = env
    p = Path(bop_path).expanduser()
    if not p.is_dir():
        raise BopInputError("dataset root is not a folder", p)
    return p


# ---------------------------------------------------------------------------------------------
# Scenes and images
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GtInstance:
    gt_id: int  # index of the instance in scene_gt.json[im_id]
    obj_id: int
    R: np.ndarray  # (3, 3) model-to-camera
    t: np.ndarray  # (3,) mm
    visib_fract: float | None = None
    bbox_visib: tuple[int, int, int, int] | None = None  # x, y, w, h
    bbox_obj: tuple[int, int, int, int] | None = None
    px_count_visib: int | None = None


@dataclass(frozen=True)
class Target:
    """One BOP19 target: estimate ``inst_count`` instances of ``obj_id`` in image (scene_id, im_id)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


class Scene:
    """One ``<split>/<scene_id:06d>`` folder. JSON files are read lazily and cached."""

    def __init__(
        self, split_dir: Path, scene_id: int, default_depth_scale: float | None = None, camera_file: Path | None = None
    ):
        self.scene_id = int(scene_id)
        self.dir = Path(split_dir) / f"{self.scene_id:06d}"
        #: the dataset camera file's depth_scale, used for images whose scene_camera entry has none
        self.default_depth_scale = default_depth_scale
        self.camera_file = camera_file
        if not self.dir.is_dir():
            raise BopInputError("scene folder not found", self.dir)

    @cached_property
    def camera(self) -> dict[int, dict]:
        """{im_id: {"K", "depth_scale"} | {"error": BopInputError}}: a bad entry (NaN in cam_K, a
        missing field, a bad depth_scale) makes that image unusable, not the scene. A missing
        ``depth_scale`` falls back to the dataset camera file's (camera[_TYPE].json, as the BOP
        toolkit's load_cam_params reads it); without one the image is unusable, with a message
        naming the file and image."""
        path = self.dir / "scene_camera.json"
        raw = read_json(path)
        if not isinstance(raw, dict):
            raise BopInputError("expected an object {im_id: {cam_K, depth_scale, ...}}", path)
        out = {}
        for key, d in raw.items():
            try:
                im_id = int(key)
            except ValueError:
                raise BopInputError(f"key '{key}' is not an image id", path) from None
            try:
                out[im_id] = self._camera_entry(key, d, path)
            except BopInputError as exc:
                out[im_id] = {"error": exc}
        return out

    def _camera_entry(self, key: str, d, path: Path) -> dict:
        if not isinstance(d, dict) or "cam_K" not in d:
            raise BopInputError(f"image {key}: missing field 'cam_K'", path)
        K = as_matrix(d["cam_K"], (3, 3), path, f"{key}.cam_K")
        if "depth_scale" in d:
            try:
                scale = float(d["depth_scale"])
            except (TypeError, ValueError):
                raise BopInputError(f"image {key}: field 'depth_scale' must be a number", path) from None
            where = f"{key}.depth_scale"
        elif self.default_depth_scale is not None:
            scale, where = float(self.default_depth_scale), f"depth_scale of {self.camera_file}"
        else:
            cam = f" or in {self.camera_file}" if self.camera_file is not None else ""
            raise BopInputError(
                f"image {key}: no 'depth_scale' (mm per depth-image unit) in this file{cam}; BOP defines no default",
                path,
            )
        if not (np.isfinite(scale) and scale > 0):
            raise BopInputError(f"image {key}: {where} must be a positive number, got {scale}", path)
        return {"K": K, "depth_scale": scale}

    def _camera_of(self, im_id: int) -> dict:
        try:
            cam = self.camera[int(im_id)]
        except KeyError:
            raise BopInputError(f"no camera for image {im_id}", self.dir / "scene_camera.json") from None
        if "error" in cam:
            raise cam["error"]
        return cam

    @cached_property
    def gt(self) -> dict[int, list[GtInstance]]:
        path = self.dir / "scene_gt.json"
        if not path.is_file():
            return {}
        raw = read_json(path)
        info_path = self.dir / "scene_gt_info.json"
        info = read_json(info_path) if info_path.is_file() else {}
        out = {}
        for key, insts in raw.items():
            im_info = info.get(key, [])
            lst = []
            for gt_id, d in enumerate(insts):
                try:
                    obj_id = int(d["obj_id"])
                except (KeyError, TypeError, ValueError):
                    raise BopInputError(f"image {key}, instance {gt_id}: missing 'obj_id'", path) from None
                R = as_matrix(d.get("cam_R_m2c"), (3, 3), path, f"{key}[{gt_id}].cam_R_m2c")
                t = as_matrix(d.get("cam_t_m2c"), (3,), path, f"{key}[{gt_id}].cam_t_m2c")
                gi = im_info[gt_id] if gt_id < len(im_info) else {}
                lst.append(
                    GtInstance(
                        gt_id,
                        obj_id,
                        R,
                        t,
                        visib_fract=float(gi["visib_fract"]) if "visib_fract" in gi else None,
                        bbox_visib=tuple(int(v) for v in gi["bbox_visib"]) if "bbox_visib" in gi else None,
                        bbox_obj=tuple(int(v) for v in gi["bbox_obj"]) if "bbox_obj" in gi else None,
                        px_count_visib=int(gi["px_count_visib"]) if "px_count_visib" in gi else None,
                    )
                )
            out[int(key)] = lst
        return out

    @property
    def im_ids(self) -> list[int]:
        return sorted(self.camera)

    def K(self, im_id: int) -> np.ndarray:
        return self._camera_of(im_id)["K"]

    def _image_path(self, folder_names, im_id: int) -> Path | None:
        for folder in folder_names:
            for ext in (".png", ".jpg", ".jpeg", ".tif", ".tiff"):
                p = self.dir / folder / f"{int(im_id):06d}{ext}"
                if p.is_file():
                    return p
        return None

    def rgb(self, im_id: int) -> np.ndarray:
        """H x W x 3 uint8 RGB (gray images are repeated to 3 channels)."""
        p = self._image_path(("rgb", "gray"), im_id)
        if p is None:
            raise BopInputError(f"no rgb/ or gray/ image for image {im_id}", self.dir)
        img = read_image(p)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        img = img[..., :3]
        if img.dtype == np.uint16:  # 16-bit colour (e.g. some tif): scale to 8 bit
            img = (img / 257.0).round().astype(np.uint8)
        return np.ascontiguousarray(img.astype(np.uint8))

    def depth_mm(self, im_id: int) -> np.ndarray:
        """H x W float32 depth along the optical axis in mm (0 = no measurement)."""
        p = self._image_path(("depth",), im_id)
        if p is None:
            raise BopInputError(f"no depth image for image {im_id}", self.dir / "depth")
        d = read_image(p)
        if d.ndim != 2:
            raise BopInputError("depth image must have one channel", p)
        scale = self._camera_of(im_id)["depth_scale"]
        return d.astype(np.float32) * np.float32(scale)

    def mask_visib(self, im_id: int, gt_id: int) -> np.ndarray:
        p = self.dir / "mask_visib" / f"{int(im_id):06d}_{int(gt_id):06d}.png"
        return read_image(p) > 0

    def mask(self, im_id: int, gt_id: int) -> np.ndarray:
        p = self.dir / "mask" / f"{int(im_id):06d}_{int(gt_id):06d}.png"
        return read_image(p) > 0


class BopDataset:
    """A BOP dataset root ``<bop_path>/<name>``.

    >>> ds = BopDataset("lmo", bop_path)            # doctest: +SKIP
    >>> ds.targets()[0], ds.models_info[1].diameter  # doctest: +SKIP
    """

    def __init__(
        self, name: str, bop_path: str | os.PathLike | None = None, split: str = "test", split_type: str | None = None
    ):
        self.name = name
        known = DATASET_PARAMS.get(name)
        reason = unsupported_reason(known) if known is not None else None
        if reason is not None:
            raise BopInputError(reason)
        self.bop_path = resolve_bop_path(bop_path)
        self.root = self.bop_path / (known.dir_name if known is not None else name)
        if not self.root.is_dir():
            raise BopInputError(
                f"dataset '{name}' not found under the dataset root (expected {self.root}/ with models/ and "
                f"{split}/; download it from https://bop.felk.cvut.cz/datasets/)",
                self.bop_path,
            )
        self.params = dataset_params(name, self.root)
        self.split = split
        if split_type is None and split == "test":
            split_type = self.params.test_split_type
        self.split_type = split_type
        self.split_name = split if not split_type else f"{split}_{split_type}"
        self.split_dir = self.root / self.split_name
        if not self.split_dir.is_dir() and (self.root / split).is_dir():
            self.split_dir, self.split_name = self.root / split, split

    # --- models -------------------------------------------------------------------------------
    def models_dir(self, eval_models: bool = False) -> Path:
        d = self.root / ("models_eval" if eval_models else "models")
        if eval_models and not d.is_dir():
            d = self.root / "models"
        return d

    @cached_property
    def models_info(self) -> dict[int, ModelInfo]:
        return read_models_info(self.models_dir(True) / "models_info.json")

    def model(self, obj_id: int, eval_models: bool = False) -> ObjectModel:
        return load_model_cached(str(self.models_dir(eval_models) / f"obj_{int(obj_id):06d}.ply"), int(obj_id))

    # --- scenes -------------------------------------------------------------------------------
    @cached_property
    def scene_ids(self) -> list[int]:
        if not self.split_dir.is_dir():
            raise BopInputError(f"split folder '{self.split_name}' not found", self.split_dir)
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def scene(self, scene_id: int) -> Scene:
        return self._scene_cached(int(scene_id))

    @cache  # noqa: B019 - one scene reader per (dataset, scene), kept for the dataset's life by design
    def _scene_cached(self, scene_id: int) -> Scene:
        cam_file, scale = self.camera_depth_scale
        return Scene(self.split_dir, scene_id, scale, cam_file)

    @cached_property
    def camera_depth_scale(self) -> tuple[Path | None, float | None]:
        """(camera file, its depth_scale) of the split: ``camera_{split_type}.json``, else the
        dataset's camera file (YCB-V: ``camera_uw.json``), else ``camera.json`` (the BOP toolkit's
        dataset_params.get_camera_params), depth_scale None when
        absent; it is the default for scene_camera entries without one."""
        names = ([f"camera_{self.split_type}.json"] if self.split_type else []) + [
            n for n in (self.params.camera_file, "camera.json") if n
        ]
        names = list(dict.fromkeys(names))
        for name in names:
            path = self.root / name
            if path.is_file():
                d = read_json(path)
                v = d.get("depth_scale") if isinstance(d, dict) else None
                try:
                    return path, (float(v) if v is not None else None)
                except (TypeError, ValueError):
                    raise BopInputError("field 'depth_scale' must be a number", path) from None
        return None, None

    # --- targets ------------------------------------------------------------------------------
    def targets(self, filename: str = "test_targets_bop19.json") -> list[Target]:
        path = self.root / filename
        raw = read_json(path)
        if not isinstance(raw, list):
            raise BopInputError("expected a list of {scene_id, im_id, obj_id, inst_count}", path)
        out = []
        for i, d in enumerate(raw):
            try:
                out.append(Target(int(d["scene_id"]), int(d["im_id"]), int(d["obj_id"]), int(d["inst_count"])))
            except (KeyError, TypeError, ValueError):
                raise BopInputError(f"entry {i}: needs integer scene_id, im_id, obj_id, inst_count", path) from None
            if out[-1].inst_count < 1:
                raise BopInputError(f"entry {i}: inst_count must be >= 1, got {out[-1].inst_count}", path)
        return out

    def __repr__(self) -> str:
        return f"BopDataset({self.name!r}, root={str(self.root)!r}, split={self.split_name!r})"


def read_image_targets(dataset: BopDataset, filename: str) -> dict[int, list[int]]:
    """{scene_id: [im_id, ...]} of a BOP24 targets file, scenes and images in order of first
    appearance (duplicates once), as the toolkit organises them."""
    path = dataset.root / filename
    if not path.is_file():
        raise BopInputError("targets file not found", path)
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BopInputError(f"invalid JSON ({exc.msg}, line {exc.lineno})", path) from None
    if not isinstance(raw, list):
        raise BopInputError("expected a list of {scene_id, im_id}", path)
    out: dict[int, dict[int, None]] = {}
    for i, d in enumerate(raw):
        try:
            out.setdefault(int(d["scene_id"]), {})[int(d["im_id"])] = None
        except (KeyError, TypeError, ValueError):
            raise BopInputError(f"entry {i}: needs integer scene_id and im_id", path) from None
    return {s: list(ims) for s, ims in out.items()}
