"""The 6D detection task (``run --task detection``, ``eval_driver --task detection``) and the
top-K detections per object of the target task, on the generated mini-split.

The pose comes from an oracle estimator (the GT pose of the instance whose visible mask is the
detection's mask), so the BOP24 scores have known values: every estimate correct -> mAP 1; one of
the four objects always wrong -> that object's AP 0 and the mAP 3/4."""

from __future__ import annotations

import json
import shutil
import types

import numpy as np
import pytest

from bop_toolkit_adapter import engine as engine_mod
from bop_toolkit_adapter.eval import driver as eval_driver
from bop_toolkit_adapter import run as runmod
from bop_toolkit_adapter.run import cli as runcli
from bop_toolkit_adapter.cli import main
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.formats.detections import load_detections
from bop_toolkit_adapter.integrity.image_record import ImageRecord
from bop_toolkit_adapter.references.provider import ReferenceProvider
from bop_toolkit_adapter.run.scoring import combined_score
from bop_toolkit_adapter.formats.submission import read_csv


class OracleEstimator:
    """The GT pose of the instance whose visible mask equals the detection's mask (else the first
    GT pose of the image, moved 1 m away); objects in ``wrong`` are moved 1 m away too. Score 0.8."""

    def __init__(self, dataset: BopDataset, wrong=()):
        self.poses, self.wrong, self.calls = {}, set(wrong), 0
        for scene_id in dataset.scene_ids:
            scene = dataset.scene(scene_id)
            for im_id, gts in scene.gt.items():
                for g in gts:
                    self.poses[scene.mask_visib(im_id, g.gt_id).tobytes()] = (g.obj_id, g.R, g.t)
        self.fallback = (None, np.eye(3), np.array([0.0, 0.0, 1000.0]))

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        self.calls += 1
        obj_id, R, t = self.poses.get(np.asarray(mask, bool).tobytes(), self.fallback)
        t = np.asarray(t, float) + (1000.0 if obj_id in self.wrong else 0.0)
        return types.SimpleNamespace(R=np.asarray(R, float), t=t, score=0.8, n_hypotheses=1, timings={})


@pytest.fixture
def mini(mini_split, tmp_path, monkeypatch):
    bop = tmp_path / "bop"
    shutil.copytree(mini_split.root, bop / "mini")
    ds = BopDataset("mini", bop)
    ns = types.SimpleNamespace(bop=bop, ds=ds, dets=mini_split.detections, tmp=tmp_path, est=OracleEstimator(ds))
    monkeypatch.setattr(runcli, "make_estimator", lambda config: ns.est)
    monkeypatch.setattr(engine_mod, "available_cores", lambda: 1)  # the oracle lives in this process
    monkeypatch.setattr(ReferenceProvider, "get", lambda self, obj_id, **kw: self.get_frame(obj_id))
    return ns


def _args(m, out, *extra, detections=None):
    return [
        "--dataset",
        "mini",
        "--bop-path",
        str(m.bop),
        "--detections",
        str(detections or m.dets),
        "--mode",
        "lightweight",
        "--out",
        str(out),
        "--quiet",
        "--no-resume",
        *extra,
    ]


def _cache(out):
    return [json.loads(ln) for ln in runmod.cache_path(out).read_text().splitlines()[1:]]


@pytest.mark.slow
def test_gt_detections_give_map_one_and_three_quarters_with_one_object_wrong(mini):
    out = mini.tmp / "ev"
    assert eval_driver.main(_args(mini, out, "--task", "detection", "--overlays", "0", detections="gt")) == 0
    s = json.loads((out / "scores_bop24.json").read_text())
    for k in ("bop24_mAP", "bop24_mAP_mssd", "bop24_mAP_mssd_mm", "bop24_mAP_mspd", "bop25_mAP", "bop25_mAP_mm"):
        assert s[k] == pytest.approx(1.0, abs=1e-9), k
    # every GT instance of every image was estimated (no target list), each with its own GT pose
    n_gt = sum(len(mini.ds.scene(sc).gt[im]) for sc in mini.ds.scene_ids for im in mini.ds.scene(sc).im_ids)
    assert len(read_csv(out / "oneviewall_mini-test.csv")) == n_gt == mini.est.calls
    mini.est = OracleEstimator(mini.ds, wrong={3})
    out2 = mini.tmp / "ev2"
    assert eval_driver.main(_args(mini, out2, "--task", "detection", "--overlays", "0", detections="gt")) == 0
    d = json.loads((out2 / "scores_bop24_details.json").read_text())
    assert d["per_object"]["mssd"]["3"] == 0.0 and d["per_object"]["mssd"]["1"] == 1.0
    assert d["bop24_mAP"] == pytest.approx(0.75, abs=1e-9)


def test_restricted_detection_task_names_the_published_targets_file(mini, capsys):
    """--task detection on some images only: the "scoring the images that were run only" line names
    the targets file where it is published (--out), not the hidden staging folder it was written in."""
    out = mini.tmp / "ev_some"
    argv = _args(mini, out, "--task", "detection", "--overlays", "0", "--max-images", "2", detections="gt")
    assert eval_driver.main(argv) == 0
    targets = out / "targets_evaluated_bop24.json"
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("scoring the images")]
    assert lines == [f"scoring the images that were run only ({targets})"]
    assert len(json.loads(targets.read_text())) == 2  # the published file is the one scored against
    assert json.loads((out / "scores_bop24.json").read_text())["bop24_mAP"] == pytest.approx(1.0, abs=1e-9)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # the staging folder is gone


def test_score_floor_and_per_image_cap(mini, capsys):
    dets = load_detections(mini.dets)
    floor = 0.5
    out = mini.tmp / "floor" / "oneviewall_mini-test.csv"
    assert main(["run", *_args(mini, out, "--task", "detection", "--score-floor", str(floor))]) == 0
    recs = _cache(out)
    got = sorted((r["scene_id"], r["im_id"], e["obj_id"], e["det_score"]) for r in recs for e in r["estimates"])
    want = sorted((d.scene_id, d.im_id, d.obj_id, d.score) for d in dets if d.score >= floor)
    assert got == want and len(want) < len(dets)  # exactly the detections at or above the floor
    out2 = mini.tmp / "cap" / "oneviewall_mini-test.csv"
    assert main(["run", *_args(mini, out2, "--task", "detection", "--score-floor", "0", "--max-per-image", "2")]) == 0
    rows = read_csv(out2)
    for r in _cache(out2):
        best = sorted((-e["score"], e["obj_id"]) for e in r["estimates"])[:2]
        mine = sorted((-e.score, e.obj_id) for e in rows if (e.scene_id, e.im_id) == (r["scene_id"], r["im_id"]))
        assert len(r["estimates"]) > 2 and [round(x[0], 6) for x in mine] == [round(x[0], 6) for x in best]


def test_records_cap_keeps_the_100_best_in_file_order():
    rng = np.random.default_rng(0)
    scores = rng.uniform(size=150)
    rec = ImageRecord(
        scene_id=1,
        im_id=0,
        time_s=1.0,
        estimates=[
            {"obj_id": i % 5 + 1, "rank": i // 5, "score": float(s), "R": np.eye(3).ravel().tolist(), "t": [0, 0, 500]}
            for i, s in enumerate(scores)
        ],
    )
    ests = runmod.records_to_estimates({(1, 0): rec}, max_per_image=100)
    assert len(ests) == 100 and sorted(e.score for e in ests) == sorted(scores.tolist())[50:]
    assert [(e.obj_id) for e in ests] == sorted(e.obj_id for e in ests)  # (object, rank) order kept
    assert len(runmod.records_to_estimates({(1, 0): rec})) == 150  # no cap in the target task


def test_target_task_estimates_k_per_object_scored_by_the_combination(mini, capsys):
    dets = load_detections(mini.dets)
    out = mini.tmp / "k" / "oneviewall_mini-test.csv"
    # every one of the K estimated: no pruning (tests/adapter/test_prune.py checks the pruned run)
    assert main(["run", *_args(mini, out, "--detections-per-object", "3", "--prune-detections", "off")]) == 0
    targets = {(t.scene_id, t.im_id, t.obj_id): t.inst_count for t in mini.ds.targets()}
    per = {}
    for d in dets:
        key = (d.scene_id, d.im_id, d.obj_id)
        if key in targets:
            per[key] = per.get(key, 0) + 1
    n_want = sum(min(n, max(3, targets[k])) for k, n in per.items())
    rows = read_csv(out)
    assert len(rows) == n_want and n_want > len(targets)  # more than one detection for some targets
    for r in _cache(out):
        for e in r["estimates"]:
            assert e["score"] == pytest.approx(combined_score(e["det_score"], e["pose_score"]))
            assert e["score"] == pytest.approx(e["det_score"] ** 3 * 0.8)
    out1 = mini.tmp / "k1" / "oneviewall_mini-test.csv"
    assert main(["run", *_args(mini, out1, "--detections-per-object", "1")]) == 0
    assert len(read_csv(out1)) == sum(min(n, targets[k]) for k, n in per.items())


def test_select_detections_k_at_least_inst_count():
    D = types.SimpleNamespace
    dets = [D(obj_id=1, score=s) for s in (0.2, 0.9, 0.5, 0.7)] + [D(obj_id=2, score=0.3)]
    sel, missing = runmod.select_detections(dets, {1: 1, 2: 1, 3: 1}, per_object=3)
    assert [(d.obj_id, d.score) for d in sel] == [(1, 0.9), (1, 0.7), (1, 0.5), (2, 0.3)] and missing == [3]
    sel, _ = runmod.select_detections(dets, {1: 4}, per_object=2)
    assert len(sel) == 4  # inst_count 4 > K
    sel, _ = runmod.select_detections(dets, {1: 1}, per_object=None)
    assert [d.score for d in sel] == [0.9]
    assert [d.score for d in runmod.select_all_detections(dets, 0.5)] == [0.9, 0.7, 0.5]


class BatchingOracle(OracleEstimator):
    """The oracle with ``estimate_many`` (what OneViewAll offers): records the size of each call;
    ``fail_batch``: the batched call raises; ``bad_mask_area``: estimate() raises on that mask."""

    def __init__(self, dataset, fail_batch=False, bad_area=None):
        super().__init__(dataset)
        self.batches, self.fail_batch, self.bad_area = [], fail_batch, bad_area

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        if self.bad_area is not None and int(np.asarray(mask).sum()) == self.bad_area:
            raise RuntimeError("this detection breaks the estimator")
        return super().estimate(reference, rgb, depth_mm, K, mask, bbox)

    def estimate_many(self, reference, rgb, depth_mm, K, masks, bboxes=None):
        self.batches.append(len(masks))
        if self.fail_batch:
            raise RuntimeError("the batched pass failed")
        return [super(BatchingOracle, self).estimate(reference, rgb, depth_mm, K, m) for m in masks]


def _image_with_k_detections(mini, k=3):
    dets = load_detections(mini.dets)
    targets = {}
    for t in mini.ds.targets():
        targets.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    for key in sorted(targets):
        sel, _ = runmod.select_detections([d for d in dets if (d.scene_id, d.im_id) == key], targets[key], k)
        counts = {}
        for d in sel:
            counts[d.obj_id] = counts.get(d.obj_id, 0) + 1
        if max(counts.values(), default=0) > 1:
            return key, sel
    raise AssertionError("no image of the mini-split has several detections of one object")


def _strip(rec):
    return [{k: v for k, v in e.items() if k not in ("wall_s", "timings")} for e in rec.estimates], rec.skips


def test_process_image_batches_the_detections_of_an_object(mini):
    """process_image hands an object's detections to estimate_many in one call; the record is
    the one of one estimate() per detection (the detector's order, ranks, scores)."""
    key, dets = _image_with_k_detections(mini)
    refs = ReferenceProvider("auto", mini.ds)
    plain = runmod.process_image(mini.ds, *key, dets, refs, OracleEstimator(mini.ds))
    est = BatchingOracle(mini.ds)
    batched = runmod.process_image(mini.ds, *key, dets, refs, est)
    counts = {}
    for d in dets:
        counts[d.obj_id] = counts.get(d.obj_id, 0) + 1
    # one call per object with several detections, holding all of them; single ones go alone
    assert sorted(est.batches) == sorted(n for n in counts.values() if n > 1) and max(est.batches) > 1
    assert _strip(batched) == _strip(plain) and len(plain.estimates) == len(dets)


def test_failed_batch_is_redone_one_detection_at_a_time(mini):
    """A batched call that raises is redone per detection: the one bad detection is a skip with its
    reason, every other detection is estimated."""
    key, dets = _image_with_k_detections(mini)
    refs = ReferenceProvider("auto", mini.ds)
    counts = {}
    for d in dets:
        counts[d.obj_id] = counts.get(d.obj_id, 0) + 1
    bad = next(d for d in dets if counts[d.obj_id] > 1)
    est = BatchingOracle(mini.ds, fail_batch=True, bad_area=int(np.asarray(bad.mask).sum()))
    rec = runmod.process_image(mini.ds, *key, dets, refs, est)
    assert est.batches and len(rec.estimates) == len(dets) - 1
    (skip,) = rec.skips
    assert skip["obj_id"] == bad.obj_id and "this detection breaks the estimator" in skip["reason"]
