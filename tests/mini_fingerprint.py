"""Numeric fingerprints of the mini-split's files, compared within tolerances that hold on any CPU.

The generator's floats come from numpy / torch kernels whose last bits depend on the CPU's vector path
(numpy's float64 sin / cos take SVML on AVX-512 and libm elsewhere; float32 reductions change order
with the vector width). A byte-for-byte hash is therefore a property of one machine. A fingerprint
holds, per file, its sha256 (equal: done) and otherwise the count, the absolute sum and a weighted sum
of its float values and of its integer values, compared within the tolerances below:

- float values: float32 (PLY) rtol 5e-7 (about 4 ulps), float64 (JSON) rtol 1e-12 of the weighted absolute sum: a
  last-bit change of every value stays inside; a real change of the generator (a moved object, a
  new mesh) is orders of magnitude beyond.
- integer values: exact in PLY faces and text; rtol 1e-6 in PNG pixels and 1e-4 in JSON integers
  (a pixel whose depth or mask flips at a rounding boundary on another CPU moves the sums by one
  unit; px_count and bbox values follow the masks).

``python tests/mini_fingerprint.py OUT_DIR`` prints the fingerprints of a generated split (what
tests/data/mini_seed0_fingerprint.json records).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np

FLOAT_RTOL = {"ply": 5e-7, "json": 1e-12, "png": 0.0, "other": 0.0}
INT_RTOL = {"ply": 0.0, "json": 1e-4, "png": 1e-6, "other": 0.0}


def _kind(path: Path) -> str:
    return {".ply": "ply", ".json": "json", ".png": "png"}.get(path.suffix.lower(), "other")


def _ply_values(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """The mini generator's binary PLY (x y z nx ny nz float32, r g b uchar; faces uchar + 3 int32)."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n_v = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    n_f = int(next(h for h in header if h.startswith("element face")).split()[-1])
    vdt = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    fdt = np.dtype([("k", "u1"), ("i", "<i4", 3)])
    v = np.frombuffer(data, vdt, n_v, end)
    f = np.frombuffer(data, fdt, n_f, end + n_v * vdt.itemsize)
    floats = np.concatenate([v["p"].ravel(), v["n"].ravel()]).astype(np.float64)
    ints = np.concatenate([v["c"].ravel().astype(np.int64), f["k"].astype(np.int64), f["i"].ravel()])
    return floats, ints


def _json_values(obj, floats: list, ints: list) -> None:
    if isinstance(obj, bool):
        ints.append(int(obj))
    elif isinstance(obj, int):
        ints.append(obj)
    elif isinstance(obj, float):
        floats.append(obj)
    elif isinstance(obj, dict):
        for k in obj:  # file order (the generator writes keys in a fixed order)
            _json_values(obj[k], floats, ints)
    elif isinstance(obj, list):
        for x in obj:
            _json_values(x, floats, ints)


def _values(path: Path) -> tuple[np.ndarray, np.ndarray]:
    kind = _kind(path)
    if kind == "ply":
        return _ply_values(path.read_bytes())
    if kind == "json":
        floats, ints = [], []
        _json_values(json.loads(path.read_text()), floats, ints)
        return np.asarray(floats, np.float64), np.asarray(ints, np.int64)
    if kind == "png":
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        return np.zeros(0), np.asarray(img, np.int64).ravel()
    return np.zeros(0), np.frombuffer(path.read_bytes(), np.uint8).astype(np.int64)


def _sums(x: np.ndarray) -> dict:
    """Count, absolute sum and a weighted sum (weights 1 + (i mod 101) / 100: a value moved to
    another place changes it), exactly rounded (math.fsum: independent of summation order)."""
    x = np.asarray(x, np.float64)
    w = 1.0 + (np.arange(len(x)) % 101) / 100.0
    return {"n": int(len(x)), "abs": math.fsum(np.abs(x) * w), "wsum": math.fsum(x * w)}


def fingerprint(path: Path) -> dict:
    floats, ints = _values(path)
    return {
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "kind": _kind(path),
        "float": _sums(floats),
        "int": _sums(ints),
    }


def fingerprints(folder: Path) -> dict[str, dict]:
    return {str(p.relative_to(folder)): fingerprint(p) for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def differences(got: dict, want: dict) -> list[str]:
    """Why ``got`` is not ``want`` within the tolerances ([] = the same file up to CPU rounding)."""
    if got["sha256"] == want["sha256"]:
        return []
    out = []
    for part, rtol in (("float", FLOAT_RTOL[want["kind"]]), ("int", INT_RTOL[want["kind"]])):
        g, w = got[part], want[part]
        if g["n"] != w["n"]:
            out.append(f"{part}: {g['n']} values, recorded {w['n']}")
            continue
        tol = rtol * max(w["abs"], 1.0)
        for key in ("abs", "wsum"):
            if abs(g[key] - w[key]) > tol:
                out.append(f"{part} {key} {g[key]!r} vs recorded {w[key]!r} (tolerance {tol:.3g})")
    return out


if __name__ == "__main__":
    json.dump(fingerprints(Path(sys.argv[1])), sys.stdout, indent=1, sort_keys=True)
    print()
