"""Rotations, the Fibonacci view lattice, back-projection and projection.

Units: millimetres for lengths, pixels for image coordinates, radians unless a name ends in
``_deg``. Camera convention: OpenCV pinhole, pixel centres at integer coordinates
(u = fx X / Z + cx). Everything accepts torch tensors (batched, on any device) and returns
tensors on the input's device; numpy arrays are converted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from .shapes import check_shape

#: what the core accepts for an array argument: a tensor (any device), a numpy array or nested lists
ArrayLike = torch.Tensor | np.ndarray | Sequence
#: a torch device, its name ("cpu", "cuda:0") or None (the default device)
DeviceLike = torch.device | str | None


def as_tensor(x: ArrayLike, dtype: torch.dtype = torch.float32, device: DeviceLike = None) -> torch.Tensor:
    """numpy / list / tensor -> tensor of ``dtype`` (keeps the device of a tensor unless given)."""
    if isinstance(x, torch.Tensor):
        return x.to(dtype=dtype, device=device if device is not None else x.device)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def cross(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """a x b over the last axis (..., 3) (componentwise; faster than torch.cross on CPU). ``out``: a
    (..., 3) tensor (or a view, e.g. columns of a larger one) to write the components into; the
    same values either way."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    if out is None:
        return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)
    o0, o1, o2 = out.unbind(-1)
    torch.sub(a1 * b2, a2 * b1, out=o0)
    torch.sub(a2 * b0, a0 * b2, out=o1)
    torch.sub(a0 * b1, a1 * b0, out=o2)
    return out


def norm3(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis of (..., 3) (faster than torch.linalg.norm on CPU)."""
    return (x * x).sum(-1).sqrt()


_SKEW_BASIS: dict = {}


def skew_basis(dtype: torch.dtype = torch.float32, device: DeviceLike = None) -> torch.Tensor:
    """(3, 9) matrix B with ``w @ B`` = [w]_x flattened row-major (entries 0 / +-1, so every
    product is exact); cached per dtype and device (a normal tensor, also when first made in
    inference mode: autograd may use it later). ``x.reshape(-1, 9) @ B.T`` gives the vector of an
    antisymmetric part, e.g. the cross-product terms of a 3x3 sum."""
    key = (dtype, str(device))
    if key not in _SKEW_BASIS:
        with torch.inference_mode(False):
            B = torch.zeros(3, 3, 3, dtype=dtype, device=device)
            B[0, 2, 1], B[0, 1, 2] = 1, -1
            B[1, 0, 2], B[1, 2, 0] = 1, -1
            B[2, 1, 0], B[2, 0, 1] = 1, -1
            _SKEW_BASIS[key] = B.reshape(3, 9)
    return _SKEW_BASIS[key]


def skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices [w]_x (one product with :func:`skew_basis`).

    Example:
        >>> skew(torch.tensor([1.0, 2.0, 3.0]))
        tensor([[ 0., -3.,  2.],
                [ 3.,  0., -1.],
                [-2.,  1.,  0.]])
    """
    return (w @ skew_basis(w.dtype, w.device)).reshape(*w.shape[:-1], 3, 3)


def so3_exp(w: torch.Tensor, small_angle_rad: float = 1e-4) -> torch.Tensor:
    """Rodrigues: axis-angle (..., 3) (radians) -> rotation matrices (..., 3, 3).

    R = I + a [w]_x + b [w]_x^2 with a = sin(theta) / theta, b = (1 - cos(theta)) / theta^2;
    below ``small_angle_rad`` the series a = 1 - theta^2 / 6, b = 1/2 - theta^2 / 24 is used.
    The gradient is finite everywhere, also at w = 0 (no square root of 0 is differentiated);
    the training loss uses ``small_angle_rad=1e-3`` (float32 1 - cos(theta) is inexact below).

    Example:
        >>> R = so3_exp(torch.tensor([0.0, 0.0, math.pi / 2]))
        >>> torch.allclose(R @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
        True
    """
    w = as_tensor(w) if not isinstance(w, torch.Tensor) else w
    theta2 = (w * w).sum(-1, keepdim=True).unsqueeze(-1)  # (...,1,1)
    small = theta2.clamp_min(0).sqrt() < small_angle_rad
    # series for small angles, exact otherwise
    th_safe = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(th_safe) / th_safe)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(th_safe)) / (th_safe * th_safe))
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    return eye + a * W + b * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3) in radians, angle in [0, pi]."""
    R = as_tensor(R) if not isinstance(R, torch.Tensor) else R
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((tr - 1) / 2).clamp(-1.0, 1.0)
    theta = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(theta)
    small = theta < 1e-4
    near_pi = theta > 2.5
    sin_safe = torch.where(small, torch.ones_like(sin), sin).clamp_min(1e-12)
    scale = torch.where(small, 0.5 + theta**2 / 12, theta / (2 * sin_safe))
    w = v * scale.unsqueeze(-1)
    if bool(near_pi.any()):
        # large angles: axis from the symmetric part, sym(R) - cos I = (1 - cos) a a^T
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        B = ((R + R.transpose(-1, -2)) / 2 - cos[..., None, None] * eye) / (1 - cos)[..., None, None].clamp_min(1e-6)
        diag = torch.diagonal(B, dim1=-2, dim2=-1).clamp_min(0)
        k = diag.argmax(-1)
        col = torch.gather(B, -1, k[..., None, None].expand(*B.shape[:-1], 1)).squeeze(-1)
        axis = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        # fix the sign with the antisymmetric part (2 sin(theta) a)
        sgn = torch.sign((axis * v).sum(-1, keepdim=True))
        sgn = torch.where(sgn == 0, torch.ones_like(sgn), sgn)
        w_pi = axis * sgn * theta.unsqueeze(-1)
        w = torch.where(near_pi.unsqueeze(-1), w_pi, w)
    return w


def rotation_angle_deg(R_a: torch.Tensor, R_b: torch.Tensor | None = None) -> torch.Tensor:
    """Geodesic angle (degrees) of R_a, or between R_a and R_b: angle(R_a R_b^T). (...,3,3) -> (...).

    This is the BOP rotation error ``re`` (bop_toolkit_lib/pose_error.py: arccos((tr(R_e R_g^-1) - 1) / 2)).

    Example:
        >>> round(float(rotation_angle_deg(rot_z(torch.tensor(math.pi / 6)), torch.eye(3))), 4)
        30.0
    """
    R_a = as_tensor(R_a) if not isinstance(R_a, torch.Tensor) else R_a
    if R_b is not None:
        R_b = as_tensor(R_b, dtype=R_a.dtype, device=R_a.device) if not isinstance(R_b, torch.Tensor) else R_b
        R_a = R_a @ R_b.transpose(-1, -2)
    tr = R_a[..., 0, 0] + R_a[..., 1, 1] + R_a[..., 2, 2]
    return torch.rad2deg(torch.acos(((tr - 1) / 2).clamp(-1.0, 1.0)))


def rot_z(angle: torch.Tensor) -> torch.Tensor:
    """(...,) radians -> (..., 3, 3) rotation about z."""
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


def orthonormalize(R: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (SVD, det +1) of (..., 3, 3).

    Example:
        >>> R = orthonormalize(torch.eye(3) + 0.01 * torch.randn(3, 3, generator=torch.Generator().manual_seed(0)))
        >>> bool(torch.allclose(R @ R.T, torch.eye(3), atol=1e-6)), round(float(torch.det(R)), 5)
        (True, 1.0)
    """
    U, _, Vh = torch.linalg.svd(R)
    d = torch.det(U @ Vh)
    D = torch.ones_like(R[..., 0])
    D[..., 2] = d
    return U @ torch.diag_embed(D) @ Vh


def backproject(depth_mm: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Depth (H, W) mm (0 = invalid) and K (3, 3) -> camera-frame points (H, W, 3) mm
    (x = (u - cx) z / fx, y = (v - cy) z / fy; invalid pixels give (0, 0, 0)).

    Example:
        >>> K = torch.tensor([[100.0, 0, 1], [0, 100.0, 1], [0, 0, 1]])
        >>> backproject(torch.full((3, 3), 500.0), K)[2, 1]  # pixel u = 1, v = 2
        tensor([  0.,   5., 500.])
    """
    depth = as_tensor(depth_mm) if not isinstance(depth_mm, torch.Tensor) else depth_mm.float()
    K = as_tensor(K, device=depth.device)
    check_shape(depth, "* H W", "depth_mm")
    check_shape(K, "3 3", "K")
    H, W = depth.shape[-2:]
    # the pixel offsets per column and per row, broadcast (the same values as a full meshgrid's)
    du = torch.arange(W, dtype=depth.dtype, device=depth.device) - K[0, 2]
    dv = (torch.arange(H, dtype=depth.dtype, device=depth.device) - K[1, 2])[:, None]
    x = du * depth / K[0, 0]
    y = dv * depth / K[1, 1]
    return torch.stack([x, y, depth], -1)


def project(points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points (..., P, 3) mm and K (3, 3) or (..., 3, 3) -> pixel coords (..., P, 2)
    (u, v). Points with z <= 0 give non-finite or meaningless coordinates; mask them yourself."""
    points = as_tensor(points) if not isinstance(points, torch.Tensor) else points
    K = as_tensor(K, dtype=points.dtype, device=points.device)
    if K.dim() == 2:
        K = K.expand(*points.shape[:-2], 3, 3)
    z = points[..., 2].clamp_min(1e-6)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    u = fx * points[..., 0] / z + cx
    v = fy * points[..., 1] / z + cy
    return torch.stack([u, v], -1)


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float32, device: DeviceLike = None) -> torch.Tensor:
    """n unit vectors (n, 3) of the Fibonacci lattice: z_i = 1 - 2 i / (n - 1),
    azimuth_i = i * pi * (3 - sqrt 5), i = 0..n-1.

    Example:
        >>> d = fibonacci_sphere(20)
        >>> d.shape, bool(torch.allclose(d.norm(dim=-1), torch.ones(20))), d[0].tolist()
        (torch.Size([20, 3]), True, [0.0, 0.0, 1.0])
    """
    if n < 1:
        raise ValueError(f"fibonacci_sphere: n must be >= 1, got {n}")
    i = torch.arange(n, dtype=torch.float64, device=device)
    z = 1 - 2 * i / max(n - 1, 1) if n > 1 else torch.zeros(1, dtype=torch.float64, device=device)
    r = (1 - z * z).clamp_min(0).sqrt()
    phi = i * math.pi * (3 - math.sqrt(5))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1).to(dtype)


def look_at(eye: torch.Tensor, target: torch.Tensor | None = None, up: torch.Tensor | None = None) -> torch.Tensor:
    """Camera-to-world rotations (N, 3, 3) of cameras at ``eye`` (N, 3) looking at ``target``
    (default origin): columns = camera x (right), y (down), z (forward) axes in world
    coordinates (OpenCV). ``up`` (3,) defaults to world z; where the view is parallel to up,
    world y is used instead.

    Example:
        >>> C = look_at(torch.tensor([[0.0, 0.0, -500.0]]))[0]  # camera on -z looking at the origin
        >>> C[:, 2].tolist()  # its optical axis is world +z
        [0.0, 0.0, 1.0]
    """
    eye = as_tensor(eye) if not isinstance(eye, torch.Tensor) else eye
    if target is None:
        target = torch.zeros_like(eye)
    if up is None:
        up = torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype, device=eye.device)
    up = up.expand_as(eye)
    z = target - eye
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x = torch.cross(z, up, dim=-1)  # right = forward x up
    bad = x.norm(dim=-1) < 1e-6
    if bool(bad.any()):
        alt = torch.tensor([0.0, 1.0, 0.0], dtype=eye.dtype, device=eye.device).expand_as(eye)
        x = torch.where(bad[:, None], torch.cross(z, alt, dim=-1), x)
    x = x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    y = torch.cross(z, x, dim=-1)
    return torch.stack([x, y, z], -1)


def crop_intrinsics(K: torch.Tensor, x0: float, y0: float, scale_x: float, scale_y: float) -> torch.Tensor:
    """Intrinsics of a crop starting at (x0, y0) (pixel centres, OpenCV) resized by
    (scale_x, scale_y) so that crop pixel u' = (u - x0) * scale_x: (3,3) -> (3,3)."""
    K = as_tensor(K)
    S = torch.tensor(
        [[scale_x, 0.0, -x0 * scale_x], [0.0, scale_y, -y0 * scale_y], [0.0, 0.0, 1.0]],
        dtype=K.dtype,
        device=K.device,
    )
    return S @ K


def normals_from_xyz(xyz: torch.Tensor, max_jump_mm: float = 20.0) -> torch.Tensor:
    """Unit surface normals (H, W, 3) of an organised point map xyz (H, W, 3) mm (z = 0 invalid),
    from central differences, oriented toward the camera (n . p < 0). Zero where a neighbour is
    invalid or farther than ``max_jump_mm`` in z (depth discontinuity)."""
    z = xyz[..., 2]
    valid = z > 0
    pad = torch.nn.functional.pad(xyz.permute(2, 0, 1)[None], (1, 1, 1, 1))[0].permute(1, 2, 0)
    left, right = pad[1:-1, :-2], pad[1:-1, 2:]
    up, down = pad[:-2, 1:-1], pad[2:, 1:-1]
    dx = right - left
    dy = down - up
    n = torch.cross(dx, dy, dim=-1)
    ok = valid & (left[..., 2] > 0) & (right[..., 2] > 0) & (up[..., 2] > 0) & (down[..., 2] > 0)
    ok = ok & (dx[..., 2].abs() < 2 * max_jump_mm) & (dy[..., 2].abs() < 2 * max_jump_mm)
    norm = n.norm(dim=-1, keepdim=True)
    ok = ok & (norm[..., 0] > 1e-9)
    n = n / norm.clamp_min(1e-9)
    flip = (n * xyz).sum(-1, keepdim=True) > 0
    n = torch.where(flip, -n, n)
    return torch.where(ok[..., None], n, torch.zeros_like(n))
