"""The hard-cnos detection simulation: its designed statistics (miss rate, confusers that outscore
the truth, mask IoU distribution) measured from masks alone, determinism, the file and the CLI."""

from __future__ import annotations

import doctest
import hashlib
import json
import math

import cv2
import numpy as np
import pytest

from bop_toolkit_adapter.sim import detection_sim
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.sim.detection_sim import (
    KINDS,
    GtMask,
    HardCnosParams,
    _parse_set,
    dataset_gt_masks,
    half_plane_part,
    main,
    mask_iou,
    mask_with_iou,
    measure,
    simulate_dataset,
    simulate_image,
    write_sim,
)
from bop_toolkit_adapter.formats.detections import load_detections
from bop_toolkit_adapter.errors import BopInputError

OBJ_IDS = (1, 2, 3, 4, 5)


def _synthetic_images(n_images=160, seed=123, shape=(120, 160)):
    """Images with 4 disjoint elliptic 'visible masks' (300-1500 px) of 4 of 5 objects, visib U(0.05, 1)."""
    rng = np.random.default_rng(seed)
    images = {}
    for im in range(n_images):
        occupied = np.zeros(shape, bool)
        gts = []
        for j, obj in enumerate(rng.permutation(OBJ_IDS)[:4]):
            for _ in range(50):
                m = np.zeros(shape, np.uint8)
                c = (int(rng.integers(20, shape[1] - 20)), int(rng.integers(20, shape[0] - 20)))
                cv2.ellipse(
                    m,
                    c,
                    (int(rng.integers(10, 22)), int(rng.integers(10, 22))),
                    float(rng.uniform(0, 180)),
                    0,
                    360,
                    1,
                    -1,
                )
                m = m.astype(bool)
                if not (m & occupied).any():
                    break
            m &= ~occupied
            occupied |= m
            gts.append(GtMask(int(obj), j, float(rng.uniform(0.05, 1.0)), m))
        images[(1, im)] = gts
    return images


@pytest.fixture(scope="module")
def synthetic():
    images = _synthetic_images()
    sims = [d for (s, i), gts in images.items() for d in simulate_image(s, i, gts, OBJ_IDS, seed=7)]
    return images, sims, measure(images, [d.detection for d in sims])


def test_miss_rate_is_as_designed(synthetic):
    images, _, m = synthetic
    p = HardCnosParams()
    vis = [g.visib_fract for gts in images.values() for g in gts if g.visib_fract >= 0.1]
    expected = float(np.mean([p.miss_prob(v) for v in vis]))
    sd = math.sqrt(expected * (1 - expected) / len(vis))
    assert m["n_instances"] == len(vis) > 450
    assert abs(m["miss_rate"] - expected) < 3.5 * sd + 0.005, (m["miss_rate"], expected)
    assert 0.1 < m["miss_rate"] < 0.3  # harder than the mild simulation (about 3 % on LM-O)


def test_false_positives_outscore_the_truth_as_designed(synthetic):
    images, sims, m = synthetic
    p = HardCnosParams()
    # a found instance is outscored by its confuser (p_confuser) or by one of Poisson(fp_rate)
    # low-score FPs of its label, U(fp_score), above the truth's score s
    lo, hi = p.fp_score
    truths = [
        d
        for d in sims
        if d.kind == "true"
        and mask_iou(d.detection.mask, _gt(images, d).mask) >= 0.5
        and _gt(images, d).visib_fract >= 0.1
    ]
    q = [min(max((hi - d.detection.score) / (hi - lo), 0.0), 1.0) for d in truths]
    expected = float(np.mean([p.p_confuser + (1 - p.p_confuser) * (1 - math.exp(-p.fp_rate * x)) for x in q]))
    sd = math.sqrt(expected * (1 - expected) / len(truths))
    assert abs(m["outscored"] - expected) < 3.5 * sd + 0.01, (m["outscored"], expected)
    assert m["outscored"] > 0.17
    # confusers score above their truth, by design
    for d in sims:
        if d.kind.startswith("confuser"):
            t = [
                x
                for x in sims
                if x.kind == "true"
                and x.detection.im_id == d.detection.im_id
                and x.detection.obj_id == d.detection.obj_id
            ]
            assert t and d.detection.score > max(x.detection.score for x in t)
    assert m["fp_per_image"] > 2.0


def _gt(images, d):
    return next(g for g in images[(d.detection.scene_id, d.detection.im_id)] if g.gt_id == d.gt_id)


def test_mask_iou_distribution_is_as_designed(synthetic):
    images, sims, m = synthetic
    ious = m["ious"]
    # mixture: 75 % U(0.7, 0.95) boundary errors, 25 % U(0.5, 0.75) partial masks
    assert ious.min() >= 0.49 and ious.max() <= 0.96
    assert abs(float(np.mean(ious < 0.7)) - 0.25 * 0.8) < 0.05
    assert abs(float(np.median(ious)) - (0.7 + 0.25 / 3)) < 0.03
    # each true detection has the IoU it was designed with, to a pixel
    for d in sims:
        if d.kind in ("true", "confuser_fragment", "fp_fragment"):
            g = _gt(images, d)
            assert abs(mask_iou(d.detection.mask, g.mask) - d.iou) <= 2.5 / g.mask.sum() + 1e-9
    kinds = {d.kind for d in sims}
    assert kinds == set(KINDS)


def test_mask_operations():
    m = np.zeros((80, 80), bool)
    m[20:60, 25:55] = True
    rng = np.random.default_rng(0)
    for q, grow in ((0.8, True), (0.8, False), (0.55, True), (0.9, False)):
        out = mask_with_iou(m, q, grow, rng)
        assert abs(mask_iou(out, m) - q) <= 1.0 / m.sum() + 1e-9
        assert (out >= m).all() if grow else (out <= m).all()
    part = half_plane_part(m, 0.4, rng)
    assert part.sum() == round(0.4 * m.sum()) and (part <= m).all()


def test_deterministic_per_seed_and_image(tmp_path):
    images = _synthetic_images(12, seed=5)

    def run(seed, order):
        sims = [d for k in order for d in simulate_image(k[0], k[1], images[k], OBJ_IDS, seed=seed)]
        path = write_sim(tmp_path / f"s{seed}_{order[0][1]}.json", sorted(sims, key=lambda d: d.detection.im_id))
        return hashlib.sha256(path.read_bytes()).hexdigest()

    keys = list(images)
    assert run(0, keys) == run(0, keys[::-1])  # image order does not matter
    assert run(0, keys) != run(1, keys)


def test_mini_split_file_and_cli(mini_split, tmp_path):
    ds = BopDataset("mini", mini_split.bop_path)
    sims = simulate_dataset(ds, seed=0)
    out = tmp_path / "hard-cnos_mini-test.json"
    assert main(["--dataset", "mini", "--bop-path", str(mini_split.bop_path), "--out", str(out), "--seed", "0"]) == 0
    dets = load_detections(out)
    assert len(dets) == len(sims)
    assert [(d.im_id, d.obj_id, d.score) for d in dets] == [
        (s.detection.im_id, s.detection.obj_id, s.detection.score) for s in sims
    ]
    raw = json.loads(out.read_text())
    assert all(isinstance(e["segmentation"]["counts"], list) for e in raw)
    m = measure(dataset_gt_masks(ds), dets)
    assert m["n_instances"] == 32 and m["fp_per_image"] > 1.0
    assert main(["--dataset", "mini", "--bop-path", str(tmp_path / "none"), "--out", str(out)]) == 2
    with pytest.raises(BopInputError, match="p_confuser"):
        _parse_set(["p_confusr=0.1"])
    assert _parse_set(["p_confuser=0.5", "fp_score=0.1,0.3"]) == HardCnosParams(p_confuser=0.5, fp_score=(0.1, 0.3))


@pytest.mark.slow
def test_lmo_statistics(lmo_dataset):
    ds = lmo_dataset
    images = [(2, i) for i in sorted(ds.scene(2).gt)[:40]]
    sims = simulate_dataset(ds, seed=0, images=images)
    gts = dataset_gt_masks(ds, images)
    m = measure(gts, [s.detection for s in sims])
    p = HardCnosParams()
    vis = [g.visib_fract for lst in gts.values() for g in lst if g.visib_fract >= 0.1]
    assert m["n_instances"] == len(vis) > 250
    assert abs(m["miss_rate"] - np.mean([p.miss_prob(v) for v in vis])) < 0.05
    assert 0.12 < m["outscored"] < 0.3
    assert abs(float(np.median(m["ious"])) - 0.783) < 0.04


def test_docstring_examples():
    res = doctest.testmod(detection_sim)
    assert res.attempted >= 2 and res.failed == 0
