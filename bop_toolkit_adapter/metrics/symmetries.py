"""Symmetry transformations of an object model, as the BOP toolkit's
``misc.get_symmetry_transformations``: the identity, every ``symmetries_discrete`` 4x4 (t in mm),
each continuous symmetry {axis, offset (mm)} discretised into ``ceil(pi / max_sym_disc_step)``
rotations (angle step 2 pi / n, t = -R offset + offset); discrete and continuous combine as
R = Rc Rd, t = Rc td + tc (continuous index fastest).

Paper: the symmetry transformations of the BOP objects, T. Hodaň, M. Sundermeyer et al., "BOP
Challenge 2020 on 6D Object Localization", ECCV Workshops 2020 (Sec. 2.3).
"""

from __future__ import annotations

import math

import numpy as np

from ..formats.dataset import ModelInfo


def axis_angle_matrix(angle_rad: float, axis) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about ``axis`` (normalised here), right-handed."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.diag([c, c, c]) + (1.0 - c) * np.outer(a, a) + s * cross


def symmetry_transformations(info: ModelInfo, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Symmetries of one model: ``R`` (S, 3, 3) and ``t`` (S, 3) mm, float64; S >= 1 (identity first).

    >>> R, t = symmetry_transformations(ModelInfo(1, 100.0, None))
    >>> R.shape, float(abs(R[0] - np.eye(3)).max())
    ((1, 3, 3), 0.0)
    """
    disc_R = [np.eye(3)]
    disc_t = [np.zeros(3)]
    for m in info.symmetries_discrete:
        m = np.asarray(m, dtype=np.float64).reshape(4, 4)
        disc_R.append(m[:3, :3])
        disc_t.append(m[:3, 3])
    cont_R, cont_t = [], []
    if info.symmetries_continuous:
        n = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / n
        for sym in info.symmetries_continuous:
            off = np.asarray(sym["offset"], dtype=np.float64).reshape(3)
            for i in range(n):
                Rc = axis_angle_matrix(i * step, sym["axis"])
                cont_R.append(Rc)
                cont_t.append(-Rc @ off + off)
    if not cont_R:
        return np.stack(disc_R), np.stack(disc_t)
    Rd, td = np.stack(disc_R), np.stack(disc_t)  # (D,3,3), (D,3)
    Rc, tc = np.stack(cont_R), np.stack(cont_t)  # (C,3,3), (C,3)
    R = np.einsum("cij,djk->dcik", Rc, Rd).reshape(-1, 3, 3)
    t = (np.einsum("cij,dj->dci", Rc, td) + tc[None]).reshape(-1, 3)
    return R, t
