"""Reference loaders: external single frame, BOP frame (file + automatic choice), rendered."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.errors import BopInputError
from bop_toolkit_adapter.references.provider import (
    ReferenceProvider,
    bop_frame,
    load_single_frame,
    look_at_pose,
    orthonormalize,
    read_references_file,
    rendered_distance_mm,
    select_bop_frames,
)

K_SYN = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])


def _plane_frame(h=48, w=64, z_mm=500.0):
    """A fronto-parallel square patch at z_mm in the middle of the image; object frame = camera
    frame shifted by t = (0, 0, z_mm)."""
    depth = np.zeros((h, w), np.float32)
    mask = np.zeros((h, w), bool)
    mask[14:34, 22:42] = True
    depth[mask] = z_mm
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[mask] = (200, 50, 25)
    return rgb, depth, mask


def write_single_frame(folder: Path, obj_id=3, depth_scale=0.1, **over):
    rgb, depth, mask = _plane_frame()
    folder.mkdir(parents=True, exist_ok=True)
    iio.imwrite(folder / "rgb.png", rgb)
    iio.imwrite(folder / "depth.png", np.round(depth / depth_scale).astype(np.uint16))
    iio.imwrite(folder / "mask.png", (mask * 255).astype(np.uint8))
    meta = {
        "cam_K": K_SYN.reshape(-1).tolist(),
        "depth_scale": depth_scale,
        "cam_R_m2c": np.eye(3).reshape(-1).tolist(),
        "cam_t_m2c": [0.0, 0.0, 500.0],
        "obj_id": obj_id,
    }
    meta.update(over)
    (folder / "frame.json").write_text(json.dumps(meta))
    return folder


def test_single_frame_roundtrip(tmp_path):
    f = load_single_frame(write_single_frame(tmp_path / "obj_000003"), 3)
    assert f.obj_id == 3 and f.rgb.shape == (48, 64, 3) and f.mask.sum() == 400
    np.testing.assert_allclose(f.depth_mm[f.mask], 500.0)  # 5000 * 0.1 mm
    pts = f.points_obj_mm()
    # object frame = camera frame minus t: z = 0, x spans (22 - 31.5) .. (41 - 31.5) px * 5 mm/px
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose([pts[:, 0].min(), pts[:, 0].max()], [-47.5, 47.5])
    np.testing.assert_allclose([pts[:, 1].min(), pts[:, 1].max()], [-47.5, 47.5])


@pytest.mark.parametrize(
    "over,needle",
    [
        ({"cam_K": [1, 2, 3]}, "cam_K"),
        ({"cam_t_m2c": None}, "cam_t_m2c"),
        ({"obj_id": 7}, "obj_id"),
        ({"depth_scale": -1}, "depth_scale"),
        ({"cam_R_m2c": [2, 0, 0, 0, 2, 0, 0, 0, 2]}, "cam_R_m2c"),
    ],
)
def test_single_frame_bad_fields_name_the_field(tmp_path, over, needle):
    folder = write_single_frame(tmp_path / "obj_000003", **over)
    with pytest.raises(BopInputError) as exc:
        load_single_frame(folder, 3)
    assert needle in str(exc.value) and "obj_000003" in str(exc.value)


def test_single_frame_bad_files(tmp_path):
    folder = write_single_frame(tmp_path / "obj_000003")
    (folder / "mask.png").unlink()
    with pytest.raises(BopInputError, match="mask.png"):
        load_single_frame(folder, 3)
    iio.imwrite(folder / "mask.png", np.zeros((48, 64), np.uint8))
    with pytest.raises(BopInputError, match="mask is empty"):
        load_single_frame(folder, 3)
    iio.imwrite(folder / "mask.png", np.full((10, 10), 255, np.uint8))
    with pytest.raises(BopInputError, match="mask is 10x10"):
        load_single_frame(folder, 3)
    (folder / "frame.json").write_text("{bad json")
    with pytest.raises(BopInputError, match="frame.json"):
        load_single_frame(folder, 3)


def test_look_at_pose_centre_and_upright():
    c = np.array([10.0, -5.0, 20.0])
    R, t = look_at_pose(c, 40.0, 30.0, 700.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ c + t, [0, 0, 700.0], atol=1e-9)  # centre on the optical axis
    up_cam = R @ np.array([0, 0, 1.0])
    assert up_cam[1] < -0.7 and abs(up_cam[0]) < 1e-9  # object +z points up in the image (-y)
    # elevation: the camera sits 40 deg above the object's x-y plane
    cam_obj = -R.T @ t - c
    assert np.degrees(np.arcsin(cam_obj[2] / np.linalg.norm(cam_obj))) == pytest.approx(40.0)


def test_rendered_distance():
    assert rendered_distance_mm(100.0, 500.0, [50, 100, 150]) == pytest.approx(500.0)  # fx D / median
    assert rendered_distance_mm(100.0, 500.0, [1.0]) == pytest.approx(3000.0)  # clamped to 30 D
    assert rendered_distance_mm(100.0, 500.0) == pytest.approx(700.0)
    assert rendered_distance_mm(100.0, 500.0, [], default_mm=900) == pytest.approx(900.0)


def test_orthonormalize():
    R0, _ = look_at_pose(np.zeros(3), 30.0, 70.0, 500.0)
    R = R0 + 0.004 * np.random.default_rng(0).standard_normal((3, 3))
    Ro = orthonormalize(R)
    np.testing.assert_allclose(Ro @ Ro.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Ro) == pytest.approx(1.0)
    assert np.abs(Ro - R0).max() < 0.5 * np.abs(R - R0).max()  # projection removes most of the noise


def test_references_file(tmp_path):
    p = tmp_path / "refs.json"
    p.write_text(
        json.dumps(
            {"1": {"split": "train", "scene_id": 1, "im_id": 4}, "2": {"folder": "ext/obj_000002"}, "3": "rendered"}
        )
    )
    e = read_references_file(p)
    assert e[1] == {"kind": "bop", "split": "train", "scene_id": 1, "im_id": 4, "gt_id": None}
    assert e[2] == {"kind": "folder", "folder": tmp_path / "ext/obj_000002"}
    assert e[3] == {"kind": "rendered"}
    p.write_text(json.dumps({"x": {}}))
    with pytest.raises(BopInputError, match="key 'x'"):
        read_references_file(p)
    p.write_text(json.dumps({"4": {"split": "train"}}))
    with pytest.raises(BopInputError, match="object 4: needs integer 'scene_id'"):
        read_references_file(p)


# ---------------------------------------------------------------------------------------------
# A tiny synthetic BOP split: two images of objects 1 and 2 with different visibilities
# ---------------------------------------------------------------------------------------------


def _write_bop_split(root: Path, split: str, images: dict[int, list[tuple[int, float]]]):
    """images: {im_id: [(obj_id, visib_fract), ...]}; each instance a 10x10 patch at 400 mm."""
    d = root / split / "000001"
    for sub in ("rgb", "depth", "mask_visib"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    cam, gt, info = {}, {}, {}
    for im_id, insts in images.items():
        depth = np.zeros((48, 64), np.uint16)
        cam[str(im_id)] = {"cam_K": K_SYN.reshape(-1).tolist(), "depth_scale": 1.0}
        gt[str(im_id)], info[str(im_id)] = [], []
        for gt_id, (obj_id, vf) in enumerate(insts):
            m = np.zeros((48, 64), bool)
            m[5 + 12 * gt_id : 15 + 12 * gt_id, 5:15] = True
            depth[m] = 400
            iio.imwrite(d / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", (m * 255).astype(np.uint8))
            gt[str(im_id)].append(
                {
                    "obj_id": obj_id,
                    "cam_R_m2c": np.eye(3).reshape(-1).tolist(),
                    "cam_t_m2c": [(9.5 - 31.5) * 4, (9.5 + 12 * gt_id - 23.5) * 4, 400.0],
                }
            )
            info[str(im_id)].append({"visib_fract": vf, "px_count_visib": int(m.sum()), "bbox_visib": [5, 5, 10, 10]})
        iio.imwrite(d / "rgb" / f"{im_id:06d}.png", np.full((48, 64, 3), 100, np.uint8))
        iio.imwrite(d / "depth" / f"{im_id:06d}.png", depth)
    (d / "scene_camera.json").write_text(json.dumps(cam))
    (d / "scene_gt.json").write_text(json.dumps(gt))
    (d / "scene_gt_info.json").write_text(json.dumps(info))


@pytest.fixture
def syn_bop(tmp_path):
    root = tmp_path / "syn"
    root.mkdir()
    (root / "dataset_params.json").write_text(json.dumps({"obj_ids": [1, 2], "im_size": [64, 48]}))
    (root / "test_targets_bop19.json").write_text(
        json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1}])
    )
    _write_bop_split(root, "test", {0: [(1, 0.9), (2, 0.5)], 1: [(1, 0.95), (2, 0.3)], 2: [(2, 0.8)]})
    _write_bop_split(root, "train", {7: [(1, 0.6), (2, 0.2)]})
    return tmp_path


def test_select_bop_frames_excludes_evaluated_images(syn_bop):
    ds = BopDataset("syn", syn_bop)
    assert select_bop_frames(ds, [1, 2]) == {1: (1, 1, 0), 2: (1, 2, 0)}
    assert select_bop_frames(ds, [1, 2], exclude=[(1, 1), (1, 2)]) == {1: (1, 0, 0), 2: (1, 0, 1)}
    assert select_bop_frames(ds, [1, 2], exclude=[(1, 0), (1, 1), (1, 2)]) == {}


def test_bop_frame_reads_instance(syn_bop):
    ds = BopDataset("syn", syn_bop)
    f = bop_frame(ds, 1, 0, 2)  # object 2 is gt_id 1 of image 0
    assert f.info["gt_id"] == 1 and f.mask.sum() == 100 and f.mask[17:27, 5:15].all()
    pts = f.points_obj_mm()
    np.testing.assert_allclose(pts.mean(0), [0.0, 0.0, 0.0], atol=1e-6)  # patch centred on t
    with pytest.raises(BopInputError, match="instance 0 is object 1, not 2"):
        bop_frame(ds, 1, 0, 2, gt_id=0)
    with pytest.raises(BopInputError, match="object 1 is not in image 2"):
        bop_frame(ds, 1, 2, 1)
    with pytest.raises(BopInputError, match="image 5 has no ground truth"):
        bop_frame(ds, 1, 5, 1)


def test_provider_auto_prefers_train_split(syn_bop):
    ds = BopDataset("syn", syn_bop)
    p = ReferenceProvider("auto", ds, exclude_images=[(1, 0)])
    assert p.auto_split() == "train"
    assert p.get_frame(1).info["im_id"] == 7
    p2 = ReferenceProvider("auto:test", ds, exclude_images=[(1, 0), (1, 1), (1, 2)])
    assert p2.get_frame(1) is None and "outside the evaluated images" in p2.missing[1]
    p3 = ReferenceProvider("auto:test", ds, exclude_images=[(1, 0)])
    assert p3.get_frame(2).info["im_id"] == 2


def test_provider_file_and_folder(syn_bop, tmp_path):
    ds = BopDataset("syn", syn_bop)
    write_single_frame(tmp_path / "ext" / "obj_000002", obj_id=2)
    refs = tmp_path / "refs.json"
    refs.write_text(json.dumps({"1": {"split": "test", "scene_id": 1, "im_id": 0}, "2": {"folder": "ext/obj_000002"}}))
    p = ReferenceProvider(str(refs), ds, exclude_images=[(1, 1)])
    assert p.get_frame(1).info["im_id"] == 0 and p.get_frame(2).source.startswith("external:")
    p_bad = ReferenceProvider(str(refs), ds, exclude_images=[(1, 0)])
    with pytest.raises(BopInputError, match="evaluated images"):
        p_bad.get_frame(1)
    pf = ReferenceProvider(str(tmp_path / "ext"), ds)
    assert pf.get_frame(1) is None and "no obj_000001/" in pf.missing[1]
    assert pf.get_frame(2).obj_id == 2
    with pytest.raises(BopInputError, match="not a folder, a file"):
        ReferenceProvider(str(tmp_path / "nope"), ds)


def test_rendered_reference_lies_on_model(tmp_path):
    """A rendered reference of a box: its points are on the box surface, in the model frame."""
    import trimesh

    from bop_toolkit_adapter.formats.dataset import ObjectModel
    from bop_toolkit_adapter.references.provider import rendered_frame

    box = trimesh.creation.box(extents=(60.0, 40.0, 80.0))
    model = ObjectModel(
        1,
        np.asarray(box.vertices, np.float32),
        np.asarray(box.faces),
        None,
        np.tile([[0.8, 0.2, 0.1]], (len(box.vertices), 1)).astype(np.float32),
    )
    K = np.array([[500.0, 0, 79.5], [0, 500.0, 59.5], [0, 0, 1]])
    f = rendered_frame(model, 1, K, 160, 120, distance_mm=600.0)
    assert f.n_valid > 500
    assert np.abs(f.rgb[f.mask].astype(int) - [204, 51, 25.5]).max() <= 1
    pts = f.points_obj_mm()
    half = np.array([30.0, 20.0, 40.0])
    on_face = np.min(np.abs(np.abs(pts) - half), axis=1)  # distance to the nearest face plane
    assert np.all(np.abs(pts) <= half + 0.5) and np.median(on_face) < 0.05 and np.max(on_face) < 1.0
    assert (pts[:, 2] > 39.5).mean() > 0.2  # seen from above: the top face is visible
    assert f.info["distance_mm"] == 600.0


# ---------------------------------------------------------------------------------------------
# With ../shared: the real LINEMOD references and LM-O
# ---------------------------------------------------------------------------------------------


@pytest.mark.shared
def test_linemod_real_references_match_lmo_models(shared_dir, lmo_dataset):
    from scipy.spatial import cKDTree

    root = shared_dir / "data" / "references" / "linemod_real"
    p = ReferenceProvider(str(root), lmo_dataset)
    assert sorted(p.folders) == [1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15]
    for obj_id in (1, 9):
        f = p.get_frame(obj_id)
        assert f.rgb.shape == (160, 160, 3) and f.K[0, 0] > 300
        d, _ = cKDTree(lmo_dataset.model(obj_id).vertices).query(f.points_obj_mm())
        assert np.median(d) < 6.0  # README: median point-to-surface 2.6 mm (vertices are a bit further)


@pytest.mark.shared
def test_lmo_auto_never_uses_evaluated_image(lmo_dataset):
    ev = [(2, 342), (2, 3)]
    choice = select_bop_frames(lmo_dataset, [5], exclude=ev)
    assert choice[5][:2] not in ev
    assert select_bop_frames(lmo_dataset, [5])[5][:2] == (2, 342)  # the most visible can otherwise
    f = bop_frame(lmo_dataset, *choice[5][:2], 5, choice[5][2])
    assert f.info["visib_fract"] > 0.9 and f.n_valid > 3000


def test_reference_rotation_held_to_the_checker_tolerance(tmp_path):
    """A sheared cam_R_m2c (det 1) is refused with the measured deviation and the CSV checker's
    tolerance; a GT-like rotation inside the tolerance is accepted; a reflection is refused."""
    from bop_toolkit_adapter.formats.submission import ORTHONORMAL_TOL

    shear = np.array([[1, 0.44, 0], [0, 1, 0], [0, 0, 1.0]])
    folder = write_single_frame(tmp_path / "a" / "obj_000003", cam_R_m2c=shear.ravel().tolist())
    with pytest.raises(BopInputError, match=r"max \|R\^T R - I\| = 0.44 > 0.02") as exc:
        load_single_frame(folder, 3)
    assert "obj_000003" in str(exc.value) and ORTHONORMAL_TOL == 0.02
    near = np.eye(3) + np.diag([0.004, -0.003, 0.002])  # like LM-O GT (deviation < 0.01)
    assert load_single_frame(write_single_frame(tmp_path / "b" / "obj_000003", cam_R_m2c=near.ravel().tolist()), 3)
    flip = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(BopInputError, match="reflection"):
        load_single_frame(write_single_frame(tmp_path / "c" / "obj_000003", cam_R_m2c=flip.ravel().tolist()), 3)


def test_single_frame_needs_depth_scale(tmp_path):
    folder = write_single_frame(tmp_path / "obj_000003")
    meta = json.loads((folder / "frame.json").read_text())
    del meta["depth_scale"]
    (folder / "frame.json").write_text(json.dumps(meta))
    with pytest.raises(BopInputError, match="missing field 'depth_scale'") as exc:
        load_single_frame(folder, 3)
    assert "frame.json" in str(exc.value)


def test_provider_reads_a_bad_reference_once(syn_bop, tmp_path, monkeypatch):
    from bop_toolkit_adapter.references import provider as refmod

    write_single_frame(tmp_path / "refs" / "obj_000003", cam_R_m2c=[1, 0.5, 0, 0, 1, 0, 0, 0, 1])
    prov = ReferenceProvider(str(tmp_path / "refs"), BopDataset("syn", syn_bop))
    calls = []
    real = refmod.load_single_frame
    monkeypatch.setattr(refmod, "load_single_frame", lambda *a: calls.append(1) or real(*a))
    for _ in range(3):
        with pytest.raises(BopInputError, match="not a rotation"):
            prov.get(3)
    assert len(calls) == 1


def test_onboarding_spec_parsing():
    from bop_toolkit_adapter.references.provider import parse_onboarding_spec

    assert parse_onboarding_spec("onboarding") == {}
    assert parse_onboarding_spec("onboarding:3=obj_000003_up:2, 5=7") == {3: "obj_000003_up:2", 5: "7"}
    with pytest.raises(BopInputError, match="'x3' is not OBJ_ID=FRAME"):
        parse_onboarding_spec("onboarding:x3")
