import json

import numpy as np
import pytest

from bop_toolkit_adapter.dataset import DATASET_PARAMS, BopDataset, dataset_params
from bop_toolkit_adapter.errors import BopInputError


def test_dataset_params_as_data():
    assert DATASET_PARAMS["itodd"].vsd_delta_mm == 5.0
    assert all(DATASET_PARAMS[n].vsd_delta_mm == 15.0 for n in ["lm", "lmo", "tless", "tudl", "icbin", "hb", "ycbv", "hope"])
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
    (root / "test_targets_bop19.json").write_text("[{\"scene_id\": 1,,}]")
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
