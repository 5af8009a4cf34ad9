"""The BOP-H3 (model-free) mini-split variant and the onboarding reference picker, end to end:
onboarding folders -> picked reference frames -> run -> BOP19 and BOP24 scores."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bop_toolkit_adapter.references import onboarding as ob
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.errors import BopInputError
from bop_toolkit_adapter.sim.mini.h3 import H3_DATASET_NAME, make_mini_h3
from bop_toolkit_adapter.references.provider import load_single_frame

pytestmark = pytest.mark.slow  # the whole module: it generates a BOP-H3 mini-split and runs on it


@pytest.fixture(scope="module")
def h3(tmp_path_factory):
    out = tmp_path_factory.mktemp("minih3")
    return make_mini_h3(out, seed=0, n_frames=5)


@pytest.fixture(scope="module")
def ds(h3):
    return BopDataset(H3_DATASET_NAME, h3.bop_path)


def test_layout_is_bop_h3(h3, ds, mini_split):
    root = h3.root
    assert sorted(p.name for p in (root / "onboarding_static").iterdir()) == [
        f"obj_{o:06d}_{s}" for o in (1, 2, 3, 4) for s in ("down", "up")
    ]
    assert not (root / "train").exists()
    folders = ob.onboarding_folders(ds)
    assert sorted(folders) == [1, 2, 3, 4] and all(len(v) == 2 for v in folders.values())
    f = ob.OnboardingFolder(folders[3][1], 3)
    assert f.dir.name == "obj_000003_up" and sorted(f.gt) == [0, 1, 2, 3, 4]
    for im_id, gts in f.gt.items():  # the object alone, fully visible, with its pose
        assert [g.obj_id for g in gts] == [3] and gts[0].visib_fract == 1.0
        R = gts[0].R
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert f.mask_visib(im_id, 0).sum() > 500 and f.depth_mm(im_id).max() > 300
    # the up and down sides rest differently: the object's up axis differs in the two folders
    up, down = (ob.OnboardingFolder(p, 3) for p in folders[3][::-1])
    cam_up = np.array(json.loads((up.dir / "scene_camera.json").read_text())["0"]["cam_R_w2c"]).reshape(3, 3)
    cam_dn = np.array(json.loads((down.dir / "scene_camera.json").read_text())["0"]["cam_R_w2c"]).reshape(3, 3)
    z_up = (cam_up.T @ up.gt[0][0].R)[2]  # world z of the model axes
    z_dn = (cam_dn.T @ down.gt[0][0].R)[2]
    assert float(z_up @ z_dn) < 0.5
    # the test scene and its detections are the mini-split's
    for name in ("scene_gt.json", "scene_gt_info.json", "rgb/000003.png"):
        assert (root / "test" / "000001" / name).read_bytes() == (
            mini_split.root / "test" / "000001" / name
        ).read_bytes()
    assert h3.detections.read_bytes() == mini_split.detections.read_bytes()
    targets = json.loads((root / "test_targets_bop24.json").read_text())
    assert targets == [{"im_id": i, "scene_id": 1} for i in range(8)]


def test_picker_prefers_visible_sharp_frames_with_depth(ds):
    f = ob.OnboardingFolder(ob.onboarding_folders(ds)[2][0], 2)
    cands = ob.measure_frames(f)
    assert len(cands) == 5 and all(q.depth_valid > 0.9 and q.visible == 1.0 for q in cands)
    ranked = ob.rank_frames(cands)
    assert ranked[0].quality == max(q.quality for q in ranked) > 0
    # a frame without depth, a blurred frame and a cut-off frame lose
    best = ranked[0]
    bad = [
        ob.FrameQuality("x", 99, 0, best.mask_px, 1.0, 0.1, best.sharpness, False),
        ob.FrameQuality("x", 98, 0, best.mask_px, 1.0, best.depth_valid, best.sharpness / 100, False),
        ob.FrameQuality("x", 97, 0, best.mask_px, 1.0, best.depth_valid, best.sharpness, True),
        ob.FrameQuality("x", 96, 0, 50, 1.0, 1.0, best.sharpness, False),
    ]
    reranked = ob.rank_frames(cands + bad)
    assert reranked[0].folder == best.folder and reranked[0].im_id == best.im_id
    assert {q.im_id for q in reranked}.isdisjoint({99, 96})  # no depth / too small: not candidates
    frame = ob.pick_frame(ds, 2)
    assert frame.obj_id == 2 and frame.n_valid > 500 and frame.info["quality"] > 0


def test_named_frame_and_errors(ds):
    fr = ob.pick_frame(ds, 1, "obj_000001_down:3")
    assert fr.info["folder"] == "obj_000001_down" and fr.info["im_id"] == 3
    assert ob.pick_frame(ds, 1, 2).info["folder"] == "obj_000001_down"  # the first folder by name
    with pytest.raises(BopInputError, match="FOLDER:IM_ID"):
        ob.pick_frame(ds, 1, "obj_000001_sideways:1")
    with pytest.raises(BopInputError, match="no GT pose"):
        ob.pick_frame(ds, 1, "obj_000001_up:77")
    with pytest.raises(BopInputError, match="no onboarding folder of object 9"):
        ob.pick_frame(ds, 9)


def test_end_to_end_from_onboarding_to_scores(h3, ds, tmp_path):
    import torch

    from bop_toolkit_adapter.cli import main
    from bop_toolkit_adapter.eval.bop24 import evaluate_bop24
    from bop_toolkit_adapter.eval.api import evaluate

    refs = tmp_path / "refs"
    assert ob.main(["--dataset", H3_DATASET_NAME, "--bop-path", str(h3.bop_path), "--out", str(refs)]) == 0
    picks = json.loads((refs / "picks.json").read_text())
    assert sorted(picks) == ["1", "2", "3", "4"]
    frame = load_single_frame(refs / "obj_000004", 4)  # the exported folder reads back as the picked frame
    src = ob.pick_frame(ds, 4)
    np.testing.assert_array_equal(frame.rgb, src.rgb)
    np.testing.assert_array_equal(frame.mask, src.mask)
    np.testing.assert_allclose(frame.t_m2c, src.t_m2c)
    torch.set_num_threads(1)
    csv = tmp_path / f"oneviewall_{H3_DATASET_NAME}-test.csv"
    rc = main(
        [
            "run",
            "--dataset",
            H3_DATASET_NAME,
            "--bop-path",
            str(h3.bop_path),
            "--detections",
            str(h3.detections),
            "--references",
            str(refs),
            "--mode",
            "lightweight",
            "--out",
            str(csv),
            "--quiet",
        ]
    )
    assert rc == 0
    s19 = evaluate(ds, csv, errors=("mssd", "mspd"), progress=False)
    s24 = evaluate_bop24(ds, csv)
    # onboarding references of the right objects: most poses are right (a wrong reference gives ~0)
    assert s19["bop19_average_recall_mssd"] > 0.5 and s19["bop19_average_recall_mspd"] > 0.5
    assert s24["bop24_mAP"] > 0.4


def test_cli_end_to_end_onboarding_references_both_tasks(h3, ds, tmp_path):
    """make eval on the BOP-H3 mini-split through the eval driver: --references onboarding (the frame
    of each object picked from its onboarding folders inside the run), the BOP19 target task and the
    6D detection task, each scored."""
    import torch

    from bop_toolkit_adapter.eval import driver as eval_driver

    torch.set_num_threads(1)
    base = [
        "--dataset",
        H3_DATASET_NAME,
        "--bop-path",
        str(h3.bop_path),
        "--detections",
        str(h3.detections),
        "--mode",
        "lightweight",
        "--quiet",
        "--no-resume",
        "--overlays",
        "0",
        "--workers",
        "1",
    ]
    out = tmp_path / "target"
    assert eval_driver.main([*base, "--references", "onboarding", "--out", str(out)]) == 0
    s19 = json.loads((out / "scores_bop19.json").read_text())
    assert s19["bop19_average_recall_mssd"] > 0.5 and s19["bop19_average_recall_mspd"] > 0.5
    run = json.loads((out / f"oneviewall_{H3_DATASET_NAME}-test_run.json").read_text())
    for obj, source in run["references_used"].items():  # the picker's frames, read in the run
        assert source == ob.pick_frame(ds, int(obj)).source
    out24 = tmp_path / "detection"
    named = "onboarding:4=obj_000004_down:1"
    assert eval_driver.main([*base, "--references", named, "--task", "detection", "--out", str(out24)]) == 0
    s24 = json.loads((out24 / "scores_bop24.json").read_text())
    assert sorted(s24) == sorted(
        [
            "bop24_average_time_per_image",
            "bop24_mAP",
            "bop24_mAP_mspd",
            "bop24_mAP_mssd",
            "bop24_mAP_mssd_mm",
            "bop25_mAP",
            "bop25_mAP_mm",
        ]
    )
    assert s24["bop24_mAP"] > 0.4
    run24 = json.loads((out24 / f"oneviewall_{H3_DATASET_NAME}-test_run.json").read_text())
    named_source = ob.pick_frame(ds, 4, "obj_000004_down:1").source
    assert run24["references_used"]["4"] == named_source != ob.pick_frame(ds, 4).source  # the named frame, not the pick


def test_run_fingerprint_sees_a_changed_onboarding_frame(h3, tmp_path):
    """The run's fingerprint records the frame picked per object and the files that decide the pick:
    a changed picked image, or another frame replaced, refuses a resume (the record differs)."""
    import shutil

    import imageio.v3 as iio

    from bop_toolkit_adapter.integrity.fingerprint import references_record
    from bop_toolkit_adapter.references.provider import ReferenceProvider

    root = tmp_path / "bop"
    shutil.copytree(h3.bop_path / H3_DATASET_NAME, root / H3_DATASET_NAME)
    dsc = BopDataset(H3_DATASET_NAME, root)

    def record():
        return references_record("onboarding", ReferenceProvider("onboarding", dsc), dsc)

    before = record()
    assert before["kind"] == "onboarding" and before == record()  # deterministic
    obj = sorted(before["choice"])[0]
    src = before["choice"][obj]["source"]
    assert src.startswith("onboarding:") and before["files"]
    folder, im = src.split("/")[-2], int(src.split("/")[-1])
    rgb_path = next((root / H3_DATASET_NAME / "onboarding_static" / folder / "rgb").glob(f"{im:06d}.*"))
    img = iio.imread(rgb_path)
    img[0, 0] = 255 - img[0, 0]
    iio.imwrite(rgb_path, img)
    changed = record()
    assert changed["files"] != before["files"] and changed["choice"][obj]["source"] == src
    # another frame of the same folder replaced by a file of another size: the listing changes
    other = next(p for p in sorted(rgb_path.parent.iterdir()) if p != rgb_path)
    other.write_bytes(other.read_bytes() + b"\0")
    assert record()["choice"][obj]["listing_sha256"] != changed["choice"][obj]["listing_sha256"]
