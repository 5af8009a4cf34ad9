"""Our dataset parameters (bop_toolkit_adapter/formats/dataset_catalog.py) against the official toolkit's, as
recorded from its dataset_params.py / eval_bop19_pose.py at the pinned commit into
tests/data/toolkit_dataset_params.json (tests/data/make_toolkit_dataset_params.py; runs without the
toolkit), and the behaviour for datasets this RGB-D method cannot run on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bop_toolkit_adapter.cli import main as cli_main
from bop_toolkit_adapter.formats.dataset import DATASET_PARAMS, BopDataset, dataset_params
from bop_toolkit_adapter.formats.dataset_catalog import BOP19_CORE, BOP_H3, unsupported_reason
from bop_toolkit_adapter.errors import BopInputError

RECORD = json.loads((Path(__file__).parents[1] / "data" / "toolkit_dataset_params.json").read_text())
TK = RECORD["datasets"]


def _runs(ids) -> list[list[int]]:
    runs: list[list[int]] = []
    for i in ids:
        if runs and runs[-1][1] == i:
            runs[-1][1] += 1
        else:
            runs.append([i, i + 1])
    return runs


def test_record_is_from_the_pinned_toolkit():
    assert RECORD["toolkit_commit"].startswith("cea62d65")
    assert len(TK) == 19


def test_every_toolkit_dataset_is_known():
    assert set(TK) == set(DATASET_PARAMS)
    assert set(BOP19_CORE) | set(BOP_H3) <= set(TK)


@pytest.mark.parametrize("name", sorted(TK))
def test_params_equal_the_toolkits(name):
    tk, ours = TK[name], DATASET_PARAMS[name]
    test = tk["test"]
    assert list(ours.obj_ids) == tk["obj_ids"]
    assert list(ours.symmetric_obj_ids) == tk["symmetric_obj_ids"]  # the `ad` error's ADI objects
    assert ours.dir_name == tk["dataset_dir"]
    assert ours.models_dir == tk["models_dir"] and tk["models_eval_dir"] == "models_eval"
    assert ours.camera_file == tk["camera_file"]
    assert _runs(ours.test_scene_ids) == test["scene_id_runs"]
    assert list(ours.error_types) == test["supported_error_types"]
    # depth range of the test split (mm)
    if test["depth_range"] is None:
        assert ours.depth_range_mm is None
    else:
        assert list(ours.depth_range_mm) == pytest.approx(test["depth_range"], abs=0)
    # VSD delta: the toolkit's where it gives one; 15 mm (5 mm for the ITODD sensor) ours otherwise
    assert ours.toolkit_vsd == (tk["vsd_delta"] is not None)
    if tk["vsd_delta"] is not None:
        assert ours.vsd_delta_mm == tk["vsd_delta"]
    else:
        assert ours.vsd_delta_mm == (5.0 if name.startswith("itodd") else 15.0)
    # the test split folder and its default split type
    expect_dir = "test" if ours.test_split_type is None else f"test_{ours.test_split_type}"
    assert test["split_dir"] == expect_dir
    if ours.layout == "classic":
        assert list(ours.im_size) == test["im_size"]
        assert test["im_modalities"] == [ours.modality, "depth"]
        assert test["image_exts"][ours.modality] == ours.image_ext
        assert test["image_exts"]["depth"] == ours.depth_ext
        assert test["eval_sensor"] is None
        for split_type, d in tk.get("test_split_types", {}).items():
            assert d["split_dir"] == f"test_{split_type}"
            assert list(dict(ours.test_split_types)[split_type]) == d["im_size"]
        assert len(ours.test_split_types) == len(tk.get("test_split_types", {}))
    else:
        sensors = {s.name: s for s in ours.sensors}
        assert set(sensors) == set(test["im_modalities"])
        for sname, mods in test["im_modalities"].items():
            s = sensors[sname]
            assert list(s.modalities) == mods
            size = test["im_size"][sname]
            for m in mods:
                assert list(s.im_size(m)) == (size[m] if isinstance(size, dict) else size)
                ext_key = f"{m}_{sname}"
                if ext_key in test["image_exts"]:
                    assert test["image_exts"][ext_key] == s.ext
        if test["eval_sensor"] == "per-scene":  # HOT3D: the sensor (and modality) follow the scene id
            for sname, (a, b) in test["scene_sensor_ranges"].items():
                assert sensors[sname].test_scene_runs == ((a, b),)
                assert sensors[sname].eval_modality == test["eval_modality_of"][sname]
        else:
            assert ours.eval_sensor == test["eval_sensor"]
            assert sensors[ours.eval_sensor].eval_modality == test["eval_modality"]
            assert list(ours.im_size) == test["im_size"][ours.eval_sensor]


def test_what_the_toolkit_does_not_say():
    """Facts from the BOP site, not the toolkit: which test GT is public (ITODD, HB and BOP-H3: no)."""
    public = {n for n, p in DATASET_PARAMS.items() if p.test_gt_public}
    assert {"lm", "lmo", "tless", "tudl", "icbin", "ycbv"} <= public
    assert not public & {"itodd", "hb", "hopev2", "handal", "hot3d"}
    assert [n for n in DATASET_PARAMS if not DATASET_PARAMS[n].has_depth] == ["hot3d"]


def test_custom_dataset_params_json(tmp_path):
    (tmp_path / "dataset_params.json").write_text(
        json.dumps(
            {
                "obj_ids": [1, 2],
                "im_size": [64, 48],
                "vsd_delta_mm": 5,
                "modality": "gray",
                "image_ext": ".tif",
                "test_split_type": "primesense",
                "depth_range_mm": [400, 900],
                "extra": "ignored",
            }
        )
    )
    p = dataset_params("mygray", tmp_path)
    assert (p.obj_ids, p.im_size, p.vsd_delta_mm, p.modality, p.image_ext) == ((1, 2), (64, 48), 5.0, "gray", ".tif")
    assert p.test_split_type == "primesense" and p.depth_range_mm == (400.0, 900.0) and p.has_depth
    (tmp_path / "dataset_params.json").write_text(json.dumps({"obj_ids": [1], "im_size": [4, 3], "modality": "ir"}))
    with pytest.raises(BopInputError, match="modality"):
        dataset_params("bad", tmp_path)


def test_unknown_name_suggests_the_toolkits():
    with pytest.raises(BopInputError, match="did you mean 'tless'"):
        dataset_params("T-LESS")
    with pytest.raises(BopInputError, match="did you mean 'hopev2'"):
        dataset_params("HOPEv2")


def test_hbs_reads_the_hb_folder(tmp_path):
    (tmp_path / "hb" / "test_primesense").mkdir(parents=True)
    ds = BopDataset("hbs", tmp_path)
    assert ds.root == tmp_path / "hb" and ds.split_name == "test_primesense"


@pytest.mark.parametrize("command", ["run", "eval"])
def test_hot3d_has_no_depth_one_line_exit_2(tmp_path, capsys, command):
    (tmp_path / "hot3d" / "test").mkdir(parents=True)
    csv = tmp_path / "x_hot3d-test.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    args = ["--dataset", "hot3d", "--bop-path", str(tmp_path)]
    if command == "run":
        args += ["--detections", str(csv), "--references", "auto", "--out", str(tmp_path / "o" / "m_hot3d-test.csv")]
    else:
        args += ["--results", str(csv), "--out", str(tmp_path / "o")]
    assert cli_main([command, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no depth" in err[0] and "RGB-D" in err[0], err
    assert "Traceback" not in err[0]


def test_multi_sensor_layout_is_refused_clearly():
    assert "multi-sensor" in unsupported_reason(DATASET_PARAMS["ipd"])
    assert unsupported_reason(DATASET_PARAMS["itodd"]) is None
    with pytest.raises(BopInputError, match="multi-sensor layout"):
        BopDataset("xyzibd", "/nonexistent")
