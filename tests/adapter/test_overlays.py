"""Overlays: projected 3-D boxes of estimates (green) and GT (blue)."""

from __future__ import annotations

import numpy as np
import pytest

from bop_toolkit_adapter.eval import overlays


def test_project_and_draw_box():
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    corners = np.array([[x, y, z] for x in (-10, 10) for y in (-10, 10) for z in (-10, 10)], float)
    uv = overlays.project_mm(corners, np.eye(3), np.array([0, 0, 200.0]), K)
    # x = +-10 mm at z = 190 / 210 mm -> 50 +- 100 * 10 / z
    np.testing.assert_allclose(uv[0], [50 - 1000 / 190, 40 - 1000 / 190])
    np.testing.assert_allclose(uv[7], [50 + 1000 / 210, 40 + 1000 / 210])
    img = np.zeros((80, 100, 3), np.uint8)
    overlays.draw_box(img, uv, overlays.GREEN, 1)
    g = (img[..., 1] > 0) & (img[..., 0] == 0) & (img[..., 2] == 0)  # anti-aliased green lines
    ys, xs = np.nonzero(g)
    assert g.sum() > 40 and 43 <= xs.min() <= 46 and 54 <= xs.max() <= 57 and not g[40, 50]  # hollow box
    behind = overlays.project_mm(corners, np.eye(3), np.array([0, 0, -200.0]), K)
    assert np.isnan(behind).all()
    img2 = np.zeros_like(img)
    overlays.draw_box(img2, behind, overlays.GREEN)  # nothing drawn for a box behind the camera
    assert not img2.any()


@pytest.mark.shared
def test_gt_csv_overlay_boxes_coincide(lmo_dataset, lmo_bop_path, tmp_path):
    """With the GT poses as estimates, every estimated (green) box covers its GT (blue) box."""
    lines = (lmo_bop_path / "results" / "test-gt_lmo-test.csv").read_text().splitlines()
    csv = tmp_path / "gt_lmo-test.csv"
    csv.write_text("\n".join([lines[0]] + [ln for ln in lines[1:] if ln.split(",")[1] == "3"]) + "\n")
    paths = overlays.write_overlays(lmo_dataset, csv, tmp_path / "ov", n_images=3)
    assert [p.name for p in paths] == ["overlay_000002_000003.png"]
    import imageio.v3 as iio

    img = iio.imread(paths[0])
    rgb = lmo_dataset.scene(2).rgb(3)
    changed = np.any(img != rgb, axis=2)
    green = np.all(img == overlays.GREEN, axis=2)
    assert green.sum() > 2000 and changed.sum() < 0.25 * changed.size
    c = overlays.box_corners_mm(lmo_dataset, 1)
    info = lmo_dataset.models_info[1]
    np.testing.assert_allclose(c.max(0) - c.min(0), info.extent, rtol=1e-6)
