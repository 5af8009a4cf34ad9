"""bop_oneviewall.geometry: rotations, lattice, back-projection / projection (synthetic, exact values)."""

import math

import pytest
import torch

from bop_oneviewall.geometry import (
    backproject,
    crop_intrinsics,
    fibonacci_sphere,
    look_at,
    normals_from_xyz,
    orthonormalize,
    project,
    rot_z,
    rotation_angle_deg,
    so3_exp,
    so3_log,
)


def test_so3_exp_log_roundtrip_and_known_values():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(500, 3, generator=g, dtype=torch.float64)
    w = w / w.norm(dim=-1, keepdim=True) * torch.rand(500, 1, generator=g, dtype=torch.float64) * 3.1
    R = so3_exp(w)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(500, 3, 3), atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(500, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(so3_log(R), w, atol=1e-8)
    # 90 deg about z maps x to y
    Rz = so3_exp(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    assert torch.allclose(
        Rz @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12
    )
    # exactly pi about y
    w_pi = torch.tensor([0.0, math.pi, 0.0], dtype=torch.float64)
    assert torch.allclose(so3_log(so3_exp(w_pi)).abs(), w_pi, atol=1e-6)
    assert torch.allclose(so3_exp(torch.zeros(3)), torch.eye(3))


def test_rotation_angle_deg():
    R = rot_z(torch.tensor([0.3, -1.0, 2.5], dtype=torch.float64))
    assert torch.allclose(
        rotation_angle_deg(R), torch.tensor([0.3, 1.0, 2.5], dtype=torch.float64) * 180 / math.pi, atol=1e-9
    )
    assert float(rotation_angle_deg(R[0], R[0])) == pytest.approx(0.0, abs=1e-5)


def test_fibonacci_sphere_formula():
    v = fibonacci_sphere(20, dtype=torch.float64)
    assert v.shape == (20, 3)
    assert torch.allclose(v.norm(dim=-1), torch.ones(20, dtype=torch.float64))
    i = torch.arange(20, dtype=torch.float64)
    assert torch.allclose(v[:, 2], 1 - 2 * i / 19)
    phi = 7 * math.pi * (3 - math.sqrt(5))
    assert v[7, 0] / v[7, 1] == pytest.approx(math.cos(phi) / math.sin(phi), rel=1e-9)


def test_look_at_points_camera_z_at_target():
    eye = torch.tensor([[0.0, -2.0, 1.0], [0.0, 0.0, 3.0], [1.0, 1.0, -1.0]])
    C = look_at(eye)
    assert torch.allclose(torch.det(C), torch.ones(3), atol=1e-6)
    fwd = -eye / eye.norm(dim=-1, keepdim=True)
    assert torch.allclose(C[..., 2], fwd, atol=1e-6)
    # for a non-degenerate view the camera's "down" (y) has negative world z (up is up)
    assert float(C[0, 2, 1]) < 0


def test_backproject_project_roundtrip_and_values():
    K = torch.tensor([[500.0, 0, 31.5], [0, 510.0, 23.0], [0, 0, 1]])
    depth = torch.full((48, 64), 800.0)
    depth[5, 7] = 0
    xyz = backproject(depth, K)
    assert xyz[10, 20].tolist() == pytest.approx([(20 - 31.5) * 800 / 500, (10 - 23) * 800 / 510, 800.0])
    assert xyz[5, 7].tolist() == [0.0, 0.0, 0.0]
    uv = project(xyz.reshape(-1, 3), K).reshape(48, 64, 2)
    vv, uu = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    ok = depth > 0
    assert torch.allclose(uv[..., 0][ok], uu[ok], atol=1e-3)
    assert torch.allclose(uv[..., 1][ok], vv[ok], atol=1e-3)


def test_crop_intrinsics_maps_pixels():
    K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    Kc = crop_intrinsics(K, 100.0, 50.0, 0.5, 0.5)
    p = torch.tensor([[30.0, -20.0, 700.0]])
    u = project(p, K)[0]
    uc = project(p, Kc)[0]
    assert uc.tolist() == pytest.approx([float(u[0] - 100) * 0.5, float(u[1] - 50) * 0.5], abs=1e-4)


def test_normals_of_a_plane():
    K = torch.tensor([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])
    # plane z = 800 + 0.5 x  ->  normal ~ (0.5, 0, -1) normalised, oriented toward the camera
    vv, uu = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    a = (uu - 32) / 500
    depth = 800 / (1 - 0.5 * a)
    n = normals_from_xyz(backproject(depth, K))
    expect = torch.tensor([0.5, 0.0, -1.0]) / math.sqrt(1.25)
    assert torch.allclose(n[10:50, 10:50].reshape(-1, 3), expect.expand(1600, 3), atol=1e-3)
    assert n[0, 0].abs().sum() == 0  # border: no neighbour


def test_orthonormalize():
    R = so3_exp(torch.tensor([0.2, -0.4, 1.0]))
    noisy = R + 0.01 * torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, 0.5]])
    Ro = orthonormalize(noisy)
    assert torch.allclose(Ro @ Ro.T, torch.eye(3), atol=1e-5)
    assert float(rotation_angle_deg(Ro, R)) < 1.0
