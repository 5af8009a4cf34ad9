"""The mini-splits of the other BOP layout families (bop_toolkit_adapter.sim.mini.layouts), generated at test
time (deterministic, no ../shared): each is read as its layout says (gray / tif images, a sensor split
type, depth in 0.1 mm units per image, several scenes) and runs end to end (``run`` then ``eval``, the
CSV passing ``check``); and the differential tests against the official toolkit on the sets under its
own names (``tless``: test_primesense, depth_scale 0.1, 720 x 540; ``itodd``: gray tif images, 1280 x
960, VSD delta 5 mm; ``ycbv``: camera_uw.json, two scenes, depth_scale 0.1 per image; ``hb``:
test_primesense at 640 x 480): our scores on tests/data/perturbed_<name>-test.csv equal the toolkit's,
recorded in tests/data/layout_toolkit_scores.json by tests/data/make_layout_toolkit_scores.py, within
2e-4 on every AR term. The BOP-H3 onboarding layout runs end to end in test_onboarding.py."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from bop_toolkit_adapter.cli import main as cli_main
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.eval.api import evaluate
from bop_toolkit_adapter.sim.mini.layouts import LAYOUT_VERSION, LAYOUTS, layout_fingerprint, make_layout

DATA = Path(__file__).resolve().parents[1] / "data"
RECORD = DATA / "layout_toolkit_scores.json"
AGREEMENT = 2e-4  # the brief's tolerance on every AR term
RUN_LAYOUTS = ("gray", "tif", "primesense", "multiscene")
TOOLKIT_SETS = ("tless", "itodd", "ycbv", "hb")  # named as the toolkit's datasets, scored by it
#: the toolkit sets whose reading and scores are checked in make test only (slow: seconds each to generate,
#: T-LESS 720 x 540, ITODD 1280 x 960, HB a second primesense set); what they read is read in the fast lane
#: too (gray, tif, a sensor split type, depth in 0.1 mm) and the fast lane keeps ycbv (camera_uw.json, two
#: scenes) against the toolkit
SLOW_SETS = ("tless", "itodd", "hb")


def _lane(keys):
    """pytest parameters of ``keys``, the SLOW_SETS marked slow."""
    return [pytest.param(k, marks=pytest.mark.slow) if k in SLOW_SETS else k for k in keys]


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """{key: (MiniSplit, BopDataset)}, generated on first use (seed 0)."""
    cache: dict = {}

    def get(key: str):
        if key not in cache:
            split = make_layout(tmp_path_factory.mktemp(key), key, seed=0)
            cache[key] = (split, BopDataset(LAYOUTS[key].dataset, split.bop_path))
        return cache[key]

    return get


def _raw(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


@pytest.mark.parametrize("key", _lane([*RUN_LAYOUTS, *TOOLKIT_SETS]))
def test_layout_files_are_read_as_the_layout_says(layouts, key):
    lay = LAYOUTS[key]
    split, ds = layouts(key)
    W, H = lay.im_size
    assert ds.split_name == lay.split_dir and ds.scene_ids == list(lay.scene_ids)
    cam = lay.camera_file or ("camera.json" if lay.split_type is None else f"camera_{lay.split_type}.json")
    assert ds.camera_depth_scale == (ds.root / cam, lay.camera_depth_scale)
    folder = "gray" if lay.modality == "gray" else "rgb"
    n_targets = 0
    for sid in ds.scene_ids:
        sc = ds.scene(sid)
        assert sc.im_ids == list(range(lay.n_images))
        for im in sc.im_ids:
            pix = _raw(sc.dir / folder / f"{im:06d}{lay.image_ext}")
            assert pix.shape == ((H, W) if lay.modality == "gray" else (H, W, 3)) and pix.dtype == np.uint8
            raw = _raw(sc.dir / "depth" / f"{im:06d}{lay.depth_ext}")
            assert raw.shape == (H, W) and raw.dtype == np.uint16
            assert sc.camera[im]["depth_scale"] == lay.depth_scale  # per image (camera.json may say otherwise)
            depth = sc.depth_mm(im)
            np.testing.assert_array_equal(depth, raw.astype(np.float32) * np.float32(lay.depth_scale))
            assert ds.scene(sid).rgb(im).shape == (H, W, 3)
            for g in sc.gt[im]:
                if g.visib_fract < 0.3:
                    continue
                # the depth in mm where the object is seen lies within a diameter of its centre
                d = depth[sc.mask_visib(im, g.gt_id) & (depth > 0)]
                assert abs(float(np.median(d)) - g.t[2]) < ds.models_info[g.obj_id].diameter, (sid, im, g.gt_id)
        n_targets += sum(1 for t in ds.targets() if t.scene_id == sid)
    assert n_targets == split.n_targets > 0
    assert {t.obj_id for t in ds.targets()} == set(lay.obj_ids)
    assert set(lay.obj_ids) <= set(ds.params.obj_ids)
    assert tuple(ds.params.im_size) == (W, H) and ds.params.vsd_delta_mm == lay.vsd_delta_mm


def test_layout_is_deterministic_and_published_whole(layouts, tmp_path, capsys):
    assert cli_main(["make-mini", "--out", str(tmp_path / "a"), "--layout", "gray"]) == 0
    assert "--dataset minigray" in capsys.readouterr().err
    a = make_layout(tmp_path / "a", "gray", seed=0)  # over an existing one: replaced whole
    b, _ = layouts("gray")  # made elsewhere, with the same seed (the module's, shared with the read test)
    c = make_layout(tmp_path / "c", "gray", seed=1)
    files = sorted(p.relative_to(a.root) for p in a.root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b.root) for p in b.root.rglob("*") if p.is_file())
    for f in files:
        assert (a.root / f).read_bytes() == (b.root / f).read_bytes(), f
    assert layout_fingerprint(a.root) == layout_fingerprint(b.root) != layout_fingerprint(c.root)
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["detections", "minigray"]  # no temporary left


@pytest.mark.slow
@pytest.mark.parametrize("key", RUN_LAYOUTS)
def test_layout_runs_end_to_end(layouts, key, tmp_path, capsys):
    """``run`` (lightweight, references picked automatically from the train split) then ``eval`` on the
    layout's mini-split; the CSV passes ``check`` and many poses are right."""
    import torch

    lay = LAYOUTS[key]
    split, ds = layouts(key)
    torch.set_num_threads(1)
    csv = tmp_path / f"oneviewall_{lay.dataset}-test.csv"
    common = ["--dataset", lay.dataset, "--bop-path", str(split.bop_path)]
    args = ["run", *common, "--detections", str(split.detections), "--references", "auto", "--mode", "lightweight"]
    assert cli_main([*args, "--out", str(csv), "--quiet"]) == 0
    assert cli_main(["check", str(csv), *common]) == 0
    out = tmp_path / "eval"
    assert cli_main(["eval", *common, "--results", str(csv), "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "scores_bop19.json").read_text())
    assert s["split"] == ds.split_name and s["n_targets"] == split.n_targets
    assert {int(k) for k in s["per_scene"]} == set(lay.scene_ids)
    # measured at seed 0 (lightweight, 3 images, 12 targets): AR 0.31 (multiscene) to 0.58 (gray), ADD(-S)
    # 0.42 to 0.67; a depth read in the wrong units (x10) or a wrong camera file gives about 0
    assert s["bop19_average_recall"] > 0.2 and s["add_s_0.1d"] > 0.3, s


def _record() -> dict:
    if not RECORD.is_file():
        pytest.skip(f"{RECORD} is missing: make it with tests/data/make_layout_toolkit_scores.py (needs the toolkit)")
    rec = json.loads(RECORD.read_text())
    assert rec["layout_version"] == LAYOUT_VERSION, "the layouts changed since the toolkit scored them: regenerate"
    return rec


@pytest.mark.float_sensitive  # the renders (depth, visib_fract) follow the CPU's float path
@pytest.mark.parametrize("name", _lane(TOOLKIT_SETS))
def test_scores_equal_the_official_toolkit(layouts, name, capsys):
    rec = _record()
    want = rec["sets"][name]
    split, ds = layouts(name)
    assert layout_fingerprint(ds.root) == want["fingerprint"], "not the set the toolkit scored (seed, generator)"
    csv = DATA / want["estimates_csv"]
    got = evaluate(ds, csv, errors=("vsd", "mssd", "mspd", "ad", "add", "adi"), progress=False)
    # the rows of obj_id 99 (not of the dataset) are ignored as the toolkit ignores them, and counted
    assert got["n_estimates"] == want["n_rows"] and got["n_estimates_foreign_obj"] > 0
    assert "not an object of dataset" in capsys.readouterr().err
    tk = want["scores"]
    pairs = {k: k for k in tk if k.startswith("bop19_average_recall")}
    pairs.update({"add_s_0.1d": "ad_0.1d", "add_0.1d": "add_0.1d", "adi_0.1d": "adi_0.1d"})
    diffs = {ours: abs(got[ours] - tk[theirs]) for ours, theirs in pairs.items()}
    assert len(pairs) == 7 and max(diffs.values()) <= AGREEMENT, diffs
    assert got["bop19_average_time_per_image"] == pytest.approx(tk["bop19_average_time_per_image"], abs=1e-9)
    # a set where the thresholds matter: neither all right nor all wrong
    assert all(0.2 < tk[k] < 0.95 for k in pairs.values() if k.startswith("bop19")), tk
