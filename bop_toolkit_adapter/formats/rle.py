"""Run-length encoding of masks (the COCO convention, without pycocotools), as the BOP detection
files carry them (bop_toolkit_adapter.formats.detections).

RLE: the mask is scanned column by column (column-major / Fortran order, i.e. down the first
column, then the second, ...); ``counts`` alternates run lengths of 0s and 1s and always starts
with a run of 0s (possibly of length 0). ``counts`` is either the plain list of run lengths
("uncompressed") or the COCO compressed string: each count, from the fourth on replaced by its
difference to the count two places before, is written as a little-endian sequence of 5-bit
chunks, each as the character ``48 + chunk`` with bit 0x20 set on all but the last chunk and bit
0x10 of the last chunk being the sign (pycocotools' maskApi.c, ``rleToString`` / ``rleFrString``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from bop_oneviewall.windows import mask_bbox_xywh

__all__ = ["rle_decode", "rle_encode", "rle_counts", "rle_to_string", "rle_from_string", "mask_bbox"]


def rle_from_string(s: str) -> np.ndarray:
    """Decode a COCO compressed RLE string into run lengths, vectorised.

    Returns (n,) int64 counts (first = zeros). Raises ValueError on a malformed string
    (characters outside 48..111, a truncated last value, or negative counts).
    """
    if not isinstance(s, str):
        raise ValueError("compressed counts must be a string")
    if len(s) == 0:
        return np.zeros(0, dtype=np.int64)
    try:
        c = np.frombuffer(s.encode("ascii"), dtype=np.uint8).astype(np.int64) - 48
    except UnicodeEncodeError:
        raise ValueError("compressed counts hold a non-ASCII character") from None
    if c.min() < 0 or c.max() > 63:
        raise ValueError("compressed counts hold a character outside '0'..'o'")
    more = (c & 0x20) != 0
    if more[-1]:
        raise ValueError("compressed counts end in the middle of a value")
    ends = np.flatnonzero(~more)  # index of the last chunk of every value
    starts = np.concatenate(([0], ends[:-1] + 1))
    value_of_char = np.repeat(np.arange(len(ends)), ends - starts + 1)
    k = np.arange(len(c)) - starts[value_of_char]  # chunk position inside its value
    if k.max() > 11:  # 12 chunks = 60 bits; more cannot be a run length
        raise ValueError("compressed counts hold a value too large")
    x = np.add.reduceat((c & 0x1F) << (5 * k), starts)  # chunks of a value are contiguous
    nbits = 5 * (ends - starts + 1)
    neg = (c[ends] & 0x10) != 0
    x[neg] -= np.left_shift(np.int64(1), nbits[neg])  # sign extension from the last chunk's bit 4
    # undo the delta coding: counts[i] += counts[i - 2] for i > 2 (both parities, separately)
    out = x.copy()
    if len(out) > 3:
        out[3::2] = np.cumsum(x[3::2]) + x[1]
        if len(out) > 4:
            out[4::2] = np.cumsum(x[4::2]) + x[2]
    if np.any(out < 0):
        raise ValueError("compressed counts decode to a negative run length")
    return out


def rle_to_string(counts: Sequence[int] | np.ndarray) -> str:
    """Encode run lengths as a COCO compressed RLE string (the inverse of ``rle_from_string``),
    vectorised over the counts."""
    cnt = np.asarray(counts, dtype=np.int64).reshape(-1)
    if len(cnt) == 0:
        return ""
    x = cnt.copy()
    if len(x) > 3:
        x[3:] = cnt[3:] - cnt[1:-2]
    # number of 5-bit chunks: the smallest k >= 1 with x in [-2^(5k-1), 2^(5k-1) - 1]
    nchunks = np.ones(len(x), dtype=np.int64)
    for k in range(1, 12):
        lim = np.int64(1) << np.int64(5 * k - 1)
        nchunks += ((x < -lim) | (x >= lim)).astype(np.int64)
    value_of_char = np.repeat(np.arange(len(x)), nchunks)
    first = np.cumsum(nchunks) - nchunks
    k = np.arange(len(value_of_char)) - first[value_of_char]
    chunk = (x[value_of_char] >> (5 * k)) & 0x1F
    chunk = chunk | np.where(k < nchunks[value_of_char] - 1, 0x20, 0)
    return (chunk + 48).astype(np.uint8).tobytes().decode("ascii")


def rle_counts(mask: np.ndarray) -> np.ndarray:
    """Run lengths of a (H, W) mask in column-major order, starting with a run of zeros
    (length 0 when the first pixel, (0, 0), is set). Returns (n,) int64; sum = H * W."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {m.shape}")
    flat = m.astype(bool).ravel(order="F")
    if flat.size == 0:
        return np.zeros(1, dtype=np.int64)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate(([0], change, [flat.size]))
    runs = np.diff(bounds).astype(np.int64)
    if flat[0]:
        runs = np.concatenate(([0], runs))
    return runs


def rle_encode(mask: np.ndarray, compressed: bool = False) -> dict:
    """(H, W) bool mask -> {"counts": list[int] (uncompressed) | str (COCO compressed), "size": [H, W]}."""
    m = np.asarray(mask)
    counts = rle_counts(m)
    h, w = int(m.shape[0]), int(m.shape[1])
    return {"counts": rle_to_string(counts) if compressed else [int(v) for v in counts], "size": [h, w]}


def _counts_array(counts) -> np.ndarray:
    """Counts of either form as (n,) int64 (ValueError when malformed)."""
    if isinstance(counts, str):
        return rle_from_string(counts)
    if isinstance(counts, (bytes, bytearray)):
        return rle_from_string(counts.decode("ascii"))
    if not isinstance(counts, (list, tuple, np.ndarray)):
        raise ValueError("counts must be a list of run lengths or a compressed string")
    try:
        a = np.asarray(counts)
    except (TypeError, ValueError):
        raise ValueError("counts must hold numbers") from None
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    if a.ndim != 1 or a.dtype.kind not in "iuf" or a.dtype == bool:
        raise ValueError("counts must be a flat list of integers")
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise ValueError("counts must be integers")
    a = a.astype(np.int64)
    if np.any(a < 0):
        raise ValueError(f"counts hold a negative run length at position {int(np.flatnonzero(a < 0)[0])}")
    return a


def _size(seg) -> tuple[int, int]:
    size = seg.get("size") if isinstance(seg, dict) else None
    if (
        not isinstance(size, (list, tuple))
        or len(size) != 2
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in size)
        or size[0] <= 0
        or size[1] <= 0
    ):
        raise ValueError(f"'size' must be [height, width] (two positive integers), got {size!r}")
    return int(size[0]), int(size[1])


def _decode_counts(counts: np.ndarray, h: int, w: int) -> np.ndarray:
    values = (np.arange(len(counts)) % 2).astype(bool)
    flat = np.repeat(values, counts)
    return flat.reshape((h, w), order="F")


def rle_decode(segmentation: dict) -> np.ndarray:
    """{"counts": list | str, "size": [H, W]} -> (H, W) bool mask. Raises ValueError when the
    counts do not sum to H * W or are malformed."""
    if not isinstance(segmentation, dict) or "counts" not in segmentation:
        raise ValueError("segmentation must be {'counts': ..., 'size': [h, w]}")
    h, w = _size(segmentation)
    counts = _counts_array(segmentation["counts"])
    total = int(counts.sum())
    if total != h * w:
        raise ValueError(f"counts sum to {total}, not height x width = {h} x {w} = {h * w}")
    return _decode_counts(counts, h, w)


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """[x, y, w, h] of a mask with w = x_max - x_min + 1 (the convention of the detection files):
    bop_oneviewall.windows.mask_bbox_xywh, except that an empty mask gives None here (the core
    raises), so a reader can report it as a skip."""
    m = torch.from_numpy(np.ascontiguousarray(np.asarray(mask), dtype=bool))
    if not bool(m.any()):
        return None
    return mask_bbox_xywh(m)
