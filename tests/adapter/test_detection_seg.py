"""The seg-grabcut detection source (GrabCut of the real RGB from noisy GT boxes): masks that follow
the image, determinism per seed, the file and the CLI on the mini-split (no ../shared needed)."""

from __future__ import annotations

import doctest
import json

import numpy as np

from bop_toolkit_adapter.sim import detection_seg
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.sim.detection_seg import KINDS, SegParams, grabcut_mask, main, noisy_box, segment_dataset
from bop_toolkit_adapter.sim.detection_sim import dataset_gt_masks, mask_iou, measure
from bop_toolkit_adapter.formats.detections import load_detections


def test_doctests():
    res = doctest.testmod(detection_seg)
    assert res.failed == 0 and res.attempted >= 2


def test_grabcut_follows_the_image_not_the_box():
    """A textured background and an object whose colour differs: the mask is the object, cut where
    the colour changes, even from a box 30 % larger than the object."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 80, (120, 160, 3)).astype(np.uint8)
    obj = np.zeros((120, 160), bool)
    obj[40:80, 50:110] = True
    obj[40:55, 50:65] = False  # a notch the box does not show
    img[obj] = (40, 200, 230)
    m = grabcut_mask(img, (41, 34, 78, 52), seed=0)
    assert mask_iou(m, obj) > 0.95
    assert not m[40:55, 50:65].any()  # the notch is background
    assert grabcut_mask(img, (41, 34, 78, 52), seed=0).tolist() == m.tolist()  # deterministic
    assert not grabcut_mask(img, (0, 0, 1, 1), seed=0).any()  # a degenerate box: nothing


def test_noisy_box_stays_in_the_image():
    rng = np.random.default_rng(1)
    for _ in range(200):
        x, y, w, h = noisy_box((150, 110, 10, 10), (120, 160), 1.3, 0.3, rng)
        assert 0 <= x and 0 <= y and w >= 4 and h >= 4 and x <= 156 and y <= 116


def test_mini_split_source_and_cli(mini_split, tmp_path, capsys):
    ds = BopDataset("mini", mini_split.bop_path)
    a = segment_dataset(ds, seed=0)
    first = sorted({(s.detection.scene_id, s.detection.im_id) for s in a})[:2]
    a_first = [s for s in a if (s.detection.scene_id, s.detection.im_id) in first]
    # deterministic per seed, image by image (two images again give what the whole run gave for them)
    b = segment_dataset(ds, seed=0, images=first)
    assert [s.detection.to_json() for s in a_first] == [s.detection.to_json() for s in b] and b
    c = segment_dataset(ds, seed=1, images=first[:1])  # another seed: other detections
    assert [s.detection.to_json() for s in a_first if (s.detection.scene_id, s.detection.im_id) == first[0]] != [
        s.detection.to_json() for s in c
    ]
    kinds = {k: sum(s.kind == k for s in a) for k in KINDS}
    assert set(s.kind for s in a) <= set(KINDS)
    gts = dataset_gt_masks(ds)
    n_inst = sum(len(v) for v in gts.values())
    assert 0.6 * n_inst <= kinds["true"] <= n_inst  # some missed, none invented
    assert kinds["fp_other"] + kinds["fp_bg"] > 0 and kinds["confuser_other"] + kinds["confuser_bg"] > 0
    true_iou = np.array([s.iou for s in a if s.kind == "true"])
    # GrabCut of the mini-split's clean renders: mostly right, some masks cut or leaking
    assert float(np.median(true_iou)) > 0.9 and float(true_iou.min()) < 0.8 and (true_iou < 0.999).sum() >= 5
    # the label-free statistics of detection_sim.measure see the same source
    m = measure(gts, [s.detection for s in a])
    assert m["n_instances"] == 32 and m["fp_per_image"] > 0.5 and m["miss_rate"] < 0.4
    for s in a:  # every detection has a mask, its box and a score in (0, 1)
        d = s.detection
        assert d.mask.sum() >= 10 and 0.0 < d.score < 1.0
        ys, xs = np.nonzero(d.mask)
        assert tuple(d.bbox) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)

    # the CLI on the same two images (the mini-split has one scene: image ids name them) writes what
    # the library gives
    assert ds.scene_ids == [first[0][0]] == [first[1][0]]
    out = tmp_path / "seg-grabcut_mini-test.json"
    ids = ",".join(str(i) for _, i in first)
    argv = ["--dataset", "mini", "--bop-path", str(mini_split.bop_path), "--out", str(out), "--seed", "0"]
    assert main([*argv, "--images", ids]) == 0
    dets = load_detections(out)
    assert [(d.im_id, d.obj_id, d.score) for d in dets] == [
        (s.detection.im_id, s.detection.obj_id, s.detection.score) for s in a_first
    ]
    raw = json.loads(out.read_text())
    assert all(isinstance(e["segmentation"]["counts"], list) for e in raw)  # uncompressed RLE, CNOS layout
    assert {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation", "time"} <= set(raw[0])
    im0 = sorted({d.im_id for d in dets})[0]
    one = tmp_path / "one.json"
    assert (
        main(["--dataset", "mini", "--bop-path", str(mini_split.bop_path), "--out", str(one), "--images", str(im0)])
        == 0
    )
    assert [d.score for d in load_detections(one)] == [d.score for d in dets if d.im_id == im0]  # per image
    assert main(["--dataset", "mini", "--bop-path", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert (
        main(["--dataset", "mini", "--bop-path", str(mini_split.bop_path), "--out", str(out), "--images", "99999"]) == 2
    )
    bad = ["--dataset", "mini", "--bop-path", str(mini_split.bop_path), "--out", str(tmp_path / "bad.json")]
    assert main(bad + ["--images", "3,abc"]) == 2
    assert "--images: '3,abc' is not a comma-separated list of image ids" in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()


def test_params_are_documented_rates():
    p = SegParams()
    assert p.miss_prob(0.05) == 0.6 and p.miss_prob(0.2) == 0.3 and p.miss_prob(0.4) == 0.1 and p.miss_prob(0.9) == 0.03
