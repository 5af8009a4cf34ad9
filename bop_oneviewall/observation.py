"""Typed observations: the query frame, a detection in it and the reference view, as frozen
dataclasses whose shapes are checked when they are made (as happypose's observation tensors), so a
wrong array is one line naming its field at the boundary, not a broadcasting error deep inside.

    QueryFrame(rgb, depth_mm, K)                          the query image
    QueryDetection(mask, bbox=None, score=1.0)            one detection of the object in it
    ReferenceView(rgb, depth_mm, mask, K, R_m2c, t_m2c)   the reference frame, -> .to_reference()

Units: depth and translations in mm (0 depth = no measurement), boxes and intrinsics in pixels
(OpenCV pinhole: u = fx X/Z + cx), poses object-to-camera. The fields hold the arrays as given (numpy
or torch, not copied); ``.to(device)`` gives the same observation as torch tensors on ``device``.
:meth:`bop_oneviewall.pipeline.OneViewAll.estimate_observation` / ``estimate_detections`` take them
and give exactly what ``estimate`` / ``estimate_many`` give on the same arrays.

Example (a 64 x 64 frame, a plate 500 mm away, and its detection):
    >>> import numpy as np
    >>> K = np.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])
    >>> depth = np.zeros((64, 64), np.float32); depth[20:45, 20:45] = 500.0
    >>> frame = QueryFrame(np.full((64, 64, 3), 128, np.uint8), depth, K)
    >>> frame.hw
    (64, 64)
    >>> det = QueryDetection(depth > 0, score=0.9)
    >>> det.bbox is None, det.score
    (True, 0.9)
    >>> check_detections(frame, [det])[0] is det
    True
    >>> frame.to("cpu").depth_mm.dtype, frame.to("cpu").K.shape
    (torch.float32, torch.Size([3, 3]))
    >>> QueryFrame(np.zeros((64, 64, 3), np.uint8), depth, K[:2])
    Traceback (most recent call last):
    ...
    bop_oneviewall.errors.BopInputError: QueryFrame.K must have shape (3, 3), got (2, 3)
    >>> check_detections(frame, [QueryDetection(np.ones((48, 64), bool))])
    Traceback (most recent call last):
    ...
    bop_oneviewall.errors.BopInputError: detections[0]: QueryDetection.mask must have shape (H, W) ...=64, got (48, 64)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from .errors import BopInputError
from .geometry import ArrayLike, DeviceLike, as_tensor
from .reference import Reference
from .shapes import check_shape


def _dtype_name(x) -> str:
    return str(x.dtype).replace("torch.", "") if hasattr(x, "dtype") else type(x).__name__


def _is_uint8(x) -> bool:
    return getattr(x, "dtype", None) in (np.uint8, torch.uint8)


def _is_bool(x) -> bool:
    return getattr(x, "dtype", None) in (np.bool_, torch.bool)


def _is_real(x) -> bool:
    """A real-valued array (float or integer, not bool or complex)."""
    dt = getattr(x, "dtype", None)
    if isinstance(dt, torch.dtype):
        return dt != torch.bool and not dt.is_complex
    return dt is not None and np.dtype(dt).kind in "fiu"


def _arrays(*xs):
    """numpy / torch arrays as given; anything else (lists) through numpy."""
    return [x if isinstance(x, (np.ndarray, torch.Tensor)) else np.asarray(x) for x in xs]


def _check_rgb(rgb, name: str, hw: dict) -> None:
    check_shape(rgb, ("H W 3", "H W"), name, hw)
    if not _is_uint8(rgb):
        raise BopInputError(f"{name} must be uint8 (0-255, RGB or grey), got {_dtype_name(rgb)}")


def _check_real(x, name: str) -> None:
    if not _is_real(x):
        raise BopInputError(f"{name} must be a real-valued array (float or integer), got {_dtype_name(x)}")


def _rgb_tensor(rgb, device) -> torch.Tensor:
    return rgb.to(device) if isinstance(rgb, torch.Tensor) else as_tensor(rgb, dtype=torch.uint8, device=device)


@dataclass(frozen=True, eq=False)
class QueryFrame:
    """The query image: rgb (H, W, 3) uint8 RGB or (H, W) uint8 grey; depth_mm (H, W) float mm along
    the optical axis, 0 = no measurement; K (3, 3) pixels (OpenCV pinhole). Shapes are checked at
    construction (BopInputError naming the field)."""

    rgb: ArrayLike
    depth_mm: ArrayLike
    K: ArrayLike

    def __post_init__(self):
        rgb, depth, K = _arrays(self.rgb, self.depth_mm, self.K)
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "depth_mm", depth)
        object.__setattr__(self, "K", K)
        hw = check_shape(depth, "H W", "QueryFrame.depth_mm")
        _check_real(depth, "QueryFrame.depth_mm")
        _check_rgb(rgb, "QueryFrame.rgb", hw)
        check_shape(K, "3 3", "QueryFrame.K")
        _check_real(K, "QueryFrame.K")

    @property
    def hw(self) -> tuple[int, int]:
        """(H, W) pixels."""
        return (int(self.depth_mm.shape[0]), int(self.depth_mm.shape[1]))

    def to(self, device: DeviceLike) -> "QueryFrame":
        """The frame as torch tensors on ``device``: rgb uint8, depth_mm and K float32."""
        return QueryFrame(
            _rgb_tensor(self.rgb, device), as_tensor(self.depth_mm, device=device), as_tensor(self.K, device=device)
        )


@dataclass(frozen=True, eq=False)
class QueryDetection:
    """One detection of the object in a query frame: mask (H, W) bool (the segmentation); bbox
    (x, y, w, h) pixels, inclusive extent (w = x_max - x_min + 1, as BOP's bbox_visib), or None for
    the mask's box; score: the detector's confidence (finite; not used by the pose, carried for the
    caller's ranking). Checked at construction (BopInputError naming the field); that the mask has
    the frame's size is checked against the frame (:func:`check_detections`)."""

    mask: ArrayLike
    bbox: Optional[tuple[float, float, float, float]] = None
    score: float = 1.0

    def __post_init__(self):
        (mask,) = _arrays(self.mask)
        object.__setattr__(self, "mask", mask)
        check_shape(mask, "H W", "QueryDetection.mask")
        if not _is_bool(mask):
            raise BopInputError(f"QueryDetection.mask must be bool, got {_dtype_name(mask)} (use mask > 0)")
        if self.bbox is not None:
            try:
                box = tuple(self.bbox)
            except TypeError:  # not a sequence
                box = ()
            if len(box) != 4 or not all(_finite_number(v) for v in box):
                raise BopInputError(
                    f"QueryDetection.bbox must be (x, y, w, h), 4 finite numbers (px), got {self.bbox!r}"
                )
            box = tuple(float(v) for v in box)
            if box[2] < 0 or box[3] < 0:
                raise BopInputError(f"QueryDetection.bbox has a negative width or height: {self.bbox!r}")
            object.__setattr__(self, "bbox", box)
        if not _finite_number(self.score):
            raise BopInputError(f"QueryDetection.score must be a finite number, got {self.score!r}")
        object.__setattr__(self, "score", float(self.score))

    def to(self, device: DeviceLike) -> "QueryDetection":
        """The detection with its mask a torch bool tensor on ``device``."""
        return QueryDetection(as_tensor(self.mask, dtype=torch.bool, device=device), self.bbox, self.score)


def _finite_number(v) -> bool:
    if isinstance(v, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def check_detections(frame: QueryFrame, detections: Sequence[QueryDetection]) -> list[QueryDetection]:
    """The detections as a list, each checked to be a QueryDetection whose mask has the frame's
    (H, W); BopInputError naming the detection's index otherwise."""
    dets = list(detections)
    hw = {"H": frame.hw[0], "W": frame.hw[1]}
    for i, d in enumerate(dets):
        if not isinstance(d, QueryDetection):
            raise BopInputError(f"detections[{i}] must be a QueryDetection, got {type(d).__name__}")
        check_shape(d.mask, "H W", f"detections[{i}]: QueryDetection.mask", hw)
    return dets


@dataclass(frozen=True, eq=False)
class ReferenceView:
    """The reference frame of an object (the arguments of
    :meth:`bop_oneviewall.reference.Reference.from_rgbd`): rgb (H, W, 3) or (H, W) uint8; depth_mm
    (H, W) float mm, 0 = no measurement; mask (H, W) bool (the object, may bleed onto the
    background); K (3, 3) pixels; R_m2c (3, 3), t_m2c (3,) mm: the object's pose in this frame (it
    defines the object frame); obj_id optional. Shapes are checked at construction (BopInputError
    naming the field); :meth:`to_reference` builds the Reference.

    Example:
        >>> import numpy as np
        >>> K = np.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])
        >>> depth = np.zeros((64, 64), np.float32); depth[20:45, 20:45] = 500.0
        >>> view = ReferenceView(np.full((64, 64, 3), 128, np.uint8), depth, depth > 0, K, np.eye(3), [0, 0, 500.0])
        >>> ref = view.to_reference()
        >>> round(ref.size_mm)  # D (mm): the norm of the plate's 5-95 % spans
        31
        >>> ReferenceView(np.full((64, 64, 3), 128, np.uint8), depth, depth > 0, K, np.eye(3), [0, 500.0])
        Traceback (most recent call last):
        ...
        bop_oneviewall.errors.BopInputError: ReferenceView.t_m2c must have shape (3,), got (2,)
    """

    rgb: ArrayLike
    depth_mm: ArrayLike
    mask: ArrayLike
    K: ArrayLike
    R_m2c: ArrayLike
    t_m2c: ArrayLike
    obj_id: Optional[int] = None

    def __post_init__(self):
        arrays = _arrays(self.rgb, self.depth_mm, self.mask, self.K, self.R_m2c, self.t_m2c)
        for name, a in zip(("rgb", "depth_mm", "mask", "K", "R_m2c", "t_m2c"), arrays):
            object.__setattr__(self, name, a)
        hw = check_shape(self.depth_mm, "H W", "ReferenceView.depth_mm")
        _check_real(self.depth_mm, "ReferenceView.depth_mm")
        _check_rgb(self.rgb, "ReferenceView.rgb", hw)
        check_shape(self.mask, "H W", "ReferenceView.mask", hw)
        if not _is_bool(self.mask):
            raise BopInputError(f"ReferenceView.mask must be bool, got {_dtype_name(self.mask)} (use mask > 0)")
        for name, spec in (("K", "3 3"), ("R_m2c", "3 3"), ("t_m2c", "3")):
            check_shape(getattr(self, name), spec, f"ReferenceView.{name}")
            _check_real(getattr(self, name), f"ReferenceView.{name}")

    @property
    def hw(self) -> tuple[int, int]:
        """(H, W) pixels."""
        return (int(self.depth_mm.shape[0]), int(self.depth_mm.shape[1]))

    def to(self, device: DeviceLike) -> "ReferenceView":
        """The view as torch tensors on ``device``: rgb uint8, mask bool, the rest float32."""
        f = [as_tensor(getattr(self, n), device=device) for n in ("depth_mm", "K", "R_m2c", "t_m2c")]
        mask = as_tensor(self.mask, dtype=torch.bool, device=device)
        return ReferenceView(_rgb_tensor(self.rgb, device), f[0], mask, f[1], f[2], f[3], self.obj_id)

    def to_reference(self, **kwargs):
        """The :class:`~bop_oneviewall.reference.Reference` of this view:
        ``Reference.from_rgbd(rgb, depth_mm, mask, K, R_m2c, t_m2c, obj_id, **kwargs)`` (keywords:
        symmetry_plane, self_check_threshold, device, config)."""
        return Reference.from_rgbd(
            self.rgb, self.depth_mm, self.mask, self.K, self.R_m2c, self.t_m2c, self.obj_id, **kwargs
        )
