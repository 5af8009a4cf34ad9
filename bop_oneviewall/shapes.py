"""Shape checks at the core's tensor entry points: one line naming the argument, the expected shape
and the shape given, before any arithmetic can fail with a broadcasting error far from the cause.

A shape is written as a string of dimensions separated by spaces: a number is that size, a
letter (or word) is a size bound on first use and held to it after (``"N 3 3"`` with ``"N 3"``:
the same N), ``*`` is any number of leading dimensions. Several accepted shapes: a tuple of strings.
"""

from __future__ import annotations

from typing import Sequence

from .errors import BopInputError

Spec = str | Sequence[str]


def _match(shape: tuple[int, ...], spec: str, sizes: dict[str, int]) -> dict[str, int] | None:
    dims = spec.split()
    if dims and dims[0] == "*":
        dims = dims[1:]
        if len(shape) < len(dims):
            return None
        shape = shape[len(shape) - len(dims) :]
    elif len(shape) != len(dims):
        return None
    bound = dict(sizes)
    for d, n in zip(dims, shape):
        if d.isdigit():
            if int(d) != n:
                return None
        elif bound.setdefault(d, n) != n:
            return None
    return bound


def _show(spec: str, sizes: dict[str, int]) -> str:
    dims = spec.split()
    named = [f"{d}={sizes[d]}" for d in dict.fromkeys(dims) if not d.isdigit() and d != "*" and d in sizes]
    body = "(" + ", ".join("..." if d == "*" else d for d in dims) + ("," if len(dims) == 1 else "") + ")"
    return body + (f" with {', '.join(named)}" if named else "")


def check_shape(x, spec: Spec, name: str, sizes: dict[str, int] | None = None) -> dict[str, int]:
    """Check that ``x`` (a tensor or array) has the shape ``spec``; ``sizes`` holds sizes bound by
    earlier checks of the same call. Returns ``sizes`` with this check's names bound; raises
    :class:`~bop_oneviewall.errors.BopInputError` (a ValueError) naming ``name`` otherwise.

    Example:
        >>> import torch
        >>> hw = check_shape(torch.zeros(480, 640), "H W", "depth_mm")
        >>> hw
        {'H': 480, 'W': 640}
        >>> check_shape(torch.zeros(480, 640, 3), "H W 3", "rgb", hw)
        {'H': 480, 'W': 640}
        >>> check_shape(torch.zeros(2, 3, 3), "N 3 3", "R")["N"]
        2
        >>> check_shape(torch.zeros(5, 3), ("3", "3 1"), "t")
        Traceback (most recent call last):
        ...
        bop_oneviewall.errors.BopInputError: t must have shape (3,) or (3, 1), got (5, 3)
        >>> check_shape(torch.zeros(480, 641), "H W", "mask", hw)
        Traceback (most recent call last):
        ...
        bop_oneviewall.errors.BopInputError: mask must have shape (H, W) with H=480, W=640, got (480, 641)
    """
    sizes = dict(sizes or {})
    specs = [spec] if isinstance(spec, str) else list(spec)
    shape = tuple(int(n) for n in getattr(x, "shape", ()))
    for s in specs:
        bound = _match(shape, s, sizes)
        if bound is not None:
            return bound
    want = " or ".join(_show(s, sizes) for s in specs)
    raise BopInputError(f"{name} must have shape {want}, got {shape}")


def check_poses(R, t, name: str = "poses") -> int:
    """N poses as the refiners and scorers take them: R (N, 3, 3), t (N, 3) mm with one N; returns N.

    Example:
        >>> import torch
        >>> check_poses(torch.eye(3).expand(4, 3, 3), torch.zeros(4, 3))
        4
        >>> check_poses(torch.eye(3).expand(4, 3, 3), torch.zeros(3))
        Traceback (most recent call last):
        ...
        bop_oneviewall.errors.BopInputError: poses: t must have shape (N, 3) with N=4, got (3,)
    """
    n = check_shape(R, "N 3 3", f"{name}: R")
    return check_shape(t, "N 3", f"{name}: t", n)["N"]
