"""bop_oneviewall.hypotheses: counts per mode, pruning, lattice construction, translation guess."""

import pytest
import torch

from bop_oneviewall.config import MODES, PipelineConfig
from bop_oneviewall.geometry import fibonacci_sphere, rotation_angle_deg
from bop_oneviewall.hypotheses import guess_translation, mode_hypotheses, rotation_hypotheses
from bop_oneviewall.windows import mask_bbox_xywh
from bop_oneviewall.errors import BopInputError


@pytest.mark.parametrize(
    "mode,prune,count",
    [
        ("lightweight", False, 40),
        ("lightweight", True, 14),
        ("standard", False, 240),
        ("standard", True, 80),
        ("full", False, 240),
    ],
)
def test_counts_per_mode(mode, prune, count):
    R = mode_hypotheses(mode, prune)
    assert R.shape == (count, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(count, 3, 3), atol=1e-5)
    assert torch.allclose(torch.det(R), torch.ones(count), atol=1e-5)


# the paper's pose-initialisation table (OneViewAll, Table pose_modes, tau = 0.35): views, in-plane step,
# N_max, N after height pruning (full: no pruning)
PAPER_TABLE = {"lightweight": (20, 180.0, 40, 14), "standard": (60, 90.0, 240, 80), "full": (60, 90.0, 240, None)}


@pytest.mark.parametrize("mode", sorted(PAPER_TABLE))
def test_mode_table_is_the_papers(mode):
    n_sphere, dphi, n_max, n_pruned = PAPER_TABLE[mode]
    spec = MODES[mode]
    assert (spec.n_sphere, spec.dphi_deg, spec.n_max, spec.n_upright) == (n_sphere, dphi, n_max, n_pruned)
    # the code's lattice gives the paper's counts
    assert mode_hypotheses(mode, prune=False).shape[0] == n_max
    if n_pruned is not None:
        assert mode_hypotheses(mode, prune=True).shape[0] == n_pruned


def test_mode_defaults():
    assert mode_hypotheses("lightweight").shape[0] == 14  # lightweight prunes by default
    assert mode_hypotheses("full").shape[0] == 240
    assert PipelineConfig(mode="standard").prune is False
    assert PipelineConfig(mode="standard", upright_pruning=True).prune is True
    assert PipelineConfig(mode="lightweight").prune is True


def test_hypotheses_look_at_the_object_from_the_lattice_views():
    R = rotation_hypotheses(20, 180.0)
    d = fibonacci_sphere(20)
    # camera position in the object frame: -R^T t with t along the optical axis -> direction = -R^T e_z
    cam_dir = -R.transpose(1, 2)[:, :, 2]
    assert torch.allclose(cam_dir, d.repeat_interleave(2, 0), atol=1e-5)
    # the two in-plane rotations of a view differ by 180 deg about the optical axis
    rel = R[1] @ R[0].T
    assert float(rotation_angle_deg(rel)) == pytest.approx(180.0, abs=1e-3)
    assert torch.allclose(rel @ torch.tensor([0.0, 0, 1]), torch.tensor([0.0, 0, 1]), atol=1e-5)


def test_pruned_views_are_upright():
    R = mode_hypotheses("standard", True)
    cam_dir = -R.transpose(1, 2)[:, :, 2]
    assert bool((cam_dir[:, 2] >= 0.35 - 1e-6).all())
    full = mode_hypotheses("standard", False)
    assert int(((-full.transpose(1, 2)[:, :, 2])[:, 2] >= 0.35).sum()) == 80


def test_lattice_covers_so3():
    """Every one of 200 seeded random rotations is within 47 deg of one of the 240 hypotheses (measured:
    44.9 deg worst, 21.8 deg median; the bound keeps a small margin), half of them within 25 deg."""
    R = mode_hypotheses("full")
    g = torch.Generator().manual_seed(0)
    q = torch.randn(200, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    Rr = torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    ang = rotation_angle_deg(Rr[:, None], R[None])  # (200, 240)
    nearest = ang.min(1).values
    assert float(nearest.max()) < 47.0
    assert float(nearest.median()) < 25.0


def test_guess_translation_values():
    K = torch.tensor([[500.0, 0, 50], [0, 500.0, 40], [0, 0, 1]])
    depth = torch.zeros(80, 100)
    mask = torch.zeros(80, 100, dtype=torch.bool)
    mask[20:31, 60:81] = True  # box centre (70, 25)
    depth[mask] = 1000.0
    depth[20, 60] = 5000.0  # an outlier does not move the median
    t = guess_translation(depth, mask, K)
    assert t.tolist() == pytest.approx([(70 - 50) / 500 * 1000, (25 - 40) / 500 * 1000, 1000.0], abs=1e-3)
    t2 = guess_translation(depth, mask, K, radius_mm=50.0)
    ray = torch.tensor([20 / 500, -15 / 500, 1.0])
    assert (t2 - t).tolist() == pytest.approx((50 * ray / ray.norm()).tolist(), abs=1e-3)
    assert mask_bbox_xywh(mask) == (60, 20, 21, 11)


def test_guess_translation_bad_inputs():
    K = torch.eye(3)
    with pytest.raises(BopInputError, match="empty"):
        guess_translation(torch.ones(5, 5), torch.zeros(5, 5, dtype=torch.bool), K)
    m = torch.zeros(5, 5, dtype=torch.bool)
    m[2, 2] = True
    with pytest.raises(BopInputError, match="no valid depth"):
        guess_translation(torch.zeros(5, 5), m, K)
