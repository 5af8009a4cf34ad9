"""Reading the small files of a BOP dataset: JSON, images, matrices; every error names the file
(and the field or line) that is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import BopInputError

__all__ = ["read_json", "read_image", "as_matrix"]


def read_json(path: Path):
    """A JSON file; BopInputError naming the file (and the line of a syntax error)."""
    path = Path(path)
    if not path.is_file():
        raise BopInputError("file not found", path)
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise BopInputError(
            f"invalid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})", path, exc.lineno
        ) from None


def read_image(path: Path) -> np.ndarray:
    """Read an image file (png, jpg, tif) as a numpy array, keeping its dtype (uint8 / uint16)."""
    import imageio.v3 as iio

    path = Path(path)
    if not path.is_file():
        raise BopInputError("image not found", path)
    try:
        return np.asarray(iio.imread(path))
    except Exception as exc:  # imageio raises many types for corrupt files
        raise BopInputError(f"cannot read image ({_short_error(exc)})", path) from None


def _short_error(exc: Exception, limit: int = 200) -> str:
    """The first line of an image reader's error, at most ``limit`` characters: a skip reason is one
    line (imageio's may add lines of advice about plugins to install, which do not apply)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    first = lines[0] if lines else type(exc).__name__
    if "decompression bomb" in first.lower():  # PIL's guard against huge images
        first = first.split(", could be decompression bomb")[0].replace("Image size", "image size")
    return first if len(first) <= limit else first[: limit - 3] + "..."


def as_matrix(values, shape, path, field_name: str) -> np.ndarray:
    """``values`` as a float64 array of ``shape``; BopInputError naming the file and the field otherwise."""
    try:
        a = np.asarray(values, dtype=np.float64).reshape(shape)
    except (TypeError, ValueError):
        raise BopInputError(f"field '{field_name}' must hold {int(np.prod(shape))} numbers", path) from None
    if not np.all(np.isfinite(a)):
        raise BopInputError(f"field '{field_name}' has NaN or inf", path)
    return a
