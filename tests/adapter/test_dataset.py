import json

import numpy as np
import pytest

from bop_toolkit_adapter.formats.dataset import DATASET_PARAMS, BopDataset, dataset_params
from bop_toolkit_adapter.errors import BopInputError


def test_dataset_params_as_data():
    assert DATASET_PARAMS["itodd"].vsd_delta_mm == 5.0
    assert all(
        DATASET_PARAMS[n].vsd_delta_mm == 15.0 for n in ["lm", "lmo", "tless", "tudl", "icbin", "hb", "ycbv", "hope"]
    )
    assert DATASET_PARAMS["lmo"].obj_ids == (1, 5, 6, 8, 9, 10, 11, 12)
    assert DATASET_PARAMS["tless"].im_size == (720, 540)


def test_unknown_dataset_names_the_problem(tmp_path):
    with pytest.raises(BopInputError, match="unknown dataset 'nope'"):
        dataset_params("nope", tmp_path)


def test_missing_root_and_bad_json(tmp_path, monkeypatch):
    monkeypatch.delenv("BOP_PATH", raising=False)
    with pytest.raises(BopInputError, match="--bop-path"):
        BopDataset("lmo", None)
    with pytest.raises(BopInputError, match="not found"):
        BopDataset("lmo", tmp_path)
    root = tmp_path / "lmo"
    (root / "test" / "000001").mkdir(parents=True)
    (root / "test_targets_bop19.json").write_text('[{"scene_id": 1,,}]')
    ds = BopDataset("lmo", tmp_path)
    with pytest.raises(BopInputError, match=r"test_targets_bop19.json:1: invalid JSON"):
        ds.targets()


def test_bop_path_from_environment(tmp_path, monkeypatch):
    (tmp_path / "lmo").mkdir()
    monkeypatch.setenv("BOP_PATH", str(tmp_path))
    assert BopDataset("lmo").root == tmp_path / "lmo"


@pytest.mark.shared
def test_read_real_lmo(lmo_dataset):
    ds = lmo_dataset
    targets = ds.targets()
    assert len(targets) == 717
    assert ds.scene_ids == [2]
    sc = ds.scene(2)
    assert len(sc.im_ids) == 100
    K = sc.K(3)
    assert K[0, 0] == pytest.approx(572.4114) and K[1, 2] == pytest.approx(242.04899)
    depth = sc.depth_mm(3)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert 500 < np.median(depth[depth > 0]) < 2000  # mm
    assert sc.rgb(3).shape == (480, 640, 3)
    gts = sc.gt[3]
    assert {g.obj_id for g in gts} == {1, 5, 6, 8, 9, 10, 11, 12}
    assert gts[0].visib_fract == pytest.approx(0.19964507542147295)
    assert sc.mask_visib(3, 0).sum() > 0
    info = ds.models_info
    assert info[1].diameter == pytest.approx(102.09865663)
    assert info[10].is_symmetric and not info[1].is_symmetric
    m = ds.model(1, eval_models=True)
    assert m.vertices.shape == (5841, 3) and m.faces.shape == (11678, 3)
    # model extent matches models_info (mm)
    ext = m.vertices.max(0) - m.vertices.min(0)
    assert np.allclose(ext, info[1].extent, atol=0.01)


def _one_scene(tmp_path, cams: dict, camera_json: dict | None):
    root = tmp_path / "bop" / "syn"
    d = root / "test" / "000001" / "depth"
    d.mkdir(parents=True)
    (root / "dataset_params.json").write_text(json.dumps({"obj_ids": [1], "im_size": [4, 3]}))
    if camera_json is not None:
        (root / "camera.json").write_text(json.dumps(camera_json))
    (root / "test" / "000001" / "scene_camera.json").write_text(json.dumps(cams))
    import imageio.v3 as iio

    for im_id in cams:
        iio.imwrite(d / f"{int(im_id):06d}.png", np.full((3, 4), 1000, np.uint16))
    return BopDataset("syn", tmp_path / "bop").scene(1)


def test_bad_camera_entry_costs_that_image_only(tmp_path):
    K = [100.0, 0, 2, 0, 100.0, 1.5, 0, 0, 1]
    scene = _one_scene(
        tmp_path,
        {
            "0": {"cam_K": K, "depth_scale": 1.0},
            "1": {"cam_K": [float("nan")] + K[1:], "depth_scale": 1.0},
            "2": {"depth_scale": 1.0},
        },
        None,
    )
    assert scene.K(0)[0, 0] == 100.0 and scene.im_ids == [0, 1, 2]
    with pytest.raises(BopInputError, match="1.cam_K' has NaN") as exc:
        scene.K(1)
    assert "scene_camera.json" in str(exc.value)
    with pytest.raises(BopInputError, match="image 2: missing field 'cam_K'"):
        scene.depth_mm(2)


def test_depth_scale_default_is_the_camera_file_else_an_error(tmp_path):
    K = [100.0, 0, 2, 0, 100.0, 1.5, 0, 0, 1]
    scene = _one_scene(
        tmp_path,
        {"0": {"cam_K": K}, "1": {"cam_K": K, "depth_scale": 1.0}},
        {"fx": 100.0, "fy": 100.0, "cx": 2, "cy": 1.5, "depth_scale": 0.1},
    )
    np.testing.assert_allclose(scene.depth_mm(0), 100.0)  # 1000 x camera.json's 0.1 mm
    np.testing.assert_allclose(scene.depth_mm(1), 1000.0)  # its own depth_scale wins
    scene = _one_scene(tmp_path / "b", {"0": {"cam_K": K}}, {"fx": 100.0, "fy": 100.0, "cx": 2, "cy": 1.5})
    with pytest.raises(BopInputError, match="image 0: no 'depth_scale'") as exc:
        scene.depth_mm(0)
    assert "scene_camera.json" in str(exc.value) and "camera.json" in str(exc.value)


def test_the_documented_use_on_the_mini_split(mini_split):
    """What BopDataset's docstring shows (its examples are skipped there: they need a dataset on
    disk), run on the generated mini-split: the targets as the JSON file lists them, the models'
    diameters from models_info.json and the vertices, a scene's images with the depth scale applied."""
    ds = BopDataset("mini", mini_split.bop_path)
    raw = json.loads((mini_split.root / "test_targets_bop19.json").read_text())
    t0 = ds.targets()[0]
    assert (t0.scene_id, t0.im_id, t0.obj_id, t0.inst_count) == tuple(
        raw[0][k] for k in ("scene_id", "im_id", "obj_id", "inst_count")
    )
    assert len(ds.targets()) == len(raw)
    info = json.loads((mini_split.root / "models_eval" / "models_info.json").read_text())
    for obj_id in ds.params.obj_ids:
        assert ds.models_info[obj_id].diameter == pytest.approx(info[str(obj_id)]["diameter"], rel=1e-12)
        v = ds.model(obj_id, eval_models=True).vertices
        span = float(np.linalg.norm(v.max(0) - v.min(0)))  # the box diagonal bounds the diameter
        assert 0.5 * span <= ds.models_info[obj_id].diameter <= span * (1 + 1e-6)
    sc = ds.scene(t0.scene_id)
    depth, rgb, K = sc.depth_mm(t0.im_id), sc.rgb(t0.im_id), sc.K(t0.im_id)
    assert rgb.shape == (*depth.shape, 3) and rgb.dtype == np.uint8 and K.shape == (3, 3)
    scale = json.loads((sc.dir / "scene_camera.json").read_text())[str(t0.im_id)].get("depth_scale", 1.0)
    import imageio.v3 as iio

    raw_depth = iio.imread(sc.dir / "depth" / f"{t0.im_id:06d}.png").astype(np.float64)
    np.testing.assert_allclose(depth, raw_depth * scale, rtol=1e-6)


def _same_model(a, b):
    fields = ("vertices", "faces", "normals", "colors", "uv", "texture")
    return a.obj_id == b.obj_id and all(
        (x is None and y is None) or (x is not None and y is not None and x.dtype == y.dtype and np.array_equal(x, y))
        for x, y in ((getattr(a, k), getattr(b, k)) for k in fields)
    )


def test_binary_ply_reader_gives_what_trimesh_gives(mini_split, lmo_bop_path, tmp_path):
    """The numpy PLY path (no trimesh import) on the mini split's and LM-O's models (both folders)
    equals the trimesh path field by field; ASCII and polygon files go to trimesh."""
    import trimesh

    from bop_toolkit_adapter.formats.models import _load_ply_trimesh, _read_binary_ply, load_ply

    files = sorted(mini_split.root.glob("models*/*.ply")) + sorted((lmo_bop_path / "lmo").glob("models*/*.ply"))
    assert len(files) >= 8 + 16
    for f in files:
        assert _read_binary_ply(f) is not None, f
        assert _same_model(load_ply(f, 7), _load_ply_trimesh(f, 7)), f
    mesh = trimesh.creation.box(extents=(10.0, 20.0, 30.0))
    ascii_path = tmp_path / "box_ascii.ply"
    ascii_path.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    assert _read_binary_ply(ascii_path) is None
    assert _same_model(load_ply(ascii_path, 1), _load_ply_trimesh(ascii_path, 1))
    quad = tmp_path / "quad.ply"
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
    header += "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    body = np.eye(4, 3, dtype="<f4").tobytes() + bytes([4]) + np.arange(4, dtype="<i4").tobytes()
    quad.write_bytes(header.encode() + body)
    assert _read_binary_ply(quad) is None  # a polygon: trimesh triangulates it
    assert load_ply(quad).faces.shape == (2, 3)
