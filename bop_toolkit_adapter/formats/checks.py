"""Checks of inputs for meaning (not only for NaN, which the readers refuse): the intrinsics of an
image. Each check returns None when the input is usable, else the one-line reason."""

from __future__ import annotations

import numpy as np

#: the principal point may lie this far outside the image, as a fraction of its width / height
#: (a crop of a larger sensor moves it out; beyond half an image the matrix is more likely wrong)
PRINCIPAL_POINT_MARGIN_FRAC = 0.5
#: tolerance on the structural zeros and the 1 of an OpenCV pinhole K (K[1,0], K[2,0], K[2,1]; K[2,2])
STRUCTURE_TOL = 1e-6


def intrinsics_problem(K: np.ndarray, width: int, height: int) -> str | None:
    """Why ``K`` (3 x 3, px, OpenCV pinhole: u = fx X/Z + s Y/Z + cx) cannot be the camera of an
    image of ``width`` x ``height`` px, or None when it can: fx and fy must be positive (a negative
    one mirrors the image: the poses would come out with t_x / t_y sign-flipped), the principal
    point within [-0.5 W, 1.5 W] x [-0.5 H, 1.5 H], and the last row (0, 0, 1), K[1,0] = 0."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not fx > 0 or not fy > 0:
        return f"focal length must be positive, got fx = {fx:g}, fy = {fy:g}"
    m = PRINCIPAL_POINT_MARGIN_FRAC
    if not (-m * width <= cx <= (1 + m) * width) or not (-m * height <= cy <= (1 + m) * height):
        return (
            f"principal point (cx, cy) = ({cx:g}, {cy:g}) lies far outside the {width} x {height} image "
            f"(allowed [{-m * width:g}, {(1 + m) * width:g}] x [{-m * height:g}, {(1 + m) * height:g}])"
        )
    if max(abs(K[1, 0]), abs(K[2, 0]), abs(K[2, 1]), abs(K[2, 2] - 1.0)) > STRUCTURE_TOL:
        return f"not a pinhole matrix: rows 2-3 must be (0, fy, cy), (0, 0, 1), got {K[1].tolist()}, {K[2].tolist()}"
    return None
