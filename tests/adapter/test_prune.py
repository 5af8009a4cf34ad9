"""Pruning of the detections that cannot be kept (target task): the bound of the CSV score, the
pruning in ``process_image`` (the rows the toolkit keeps are the same as without it, ties
included), and the run's ``--prune-detections`` switch, on synthetic scores and the generated
mini-split."""

from __future__ import annotations

import types

import numpy as np
import pytest

from bop_oneviewall.observation import QueryDetection
from bop_toolkit_adapter.metrics.matching import top_estimates
from bop_toolkit_adapter.run import process as proc
from bop_toolkit_adapter.run.scoring import combined_score, score_upper_bound


def test_combined_score_never_exceeds_its_upper_bound():
    """The pruning is exact only while this holds: a change of the combination must keep it true.
    Random detector scores (also outside [0, 1]) and pose scores (negative, above 1, NaN, inf),
    plus the edges."""
    rng = np.random.default_rng(0)
    dets = np.concatenate([rng.uniform(-0.5, 1.5, 20000), rng.uniform(0, 1, 20000), [0.0, 1.0, 1e-300, 0.5]])
    poses = np.concatenate([rng.normal(0.5, 0.8, 20000), rng.uniform(0.99, 1.01, 20000), [np.nan, np.inf, -np.inf, 1]])
    for d, p in zip(dets, poses):
        assert combined_score(d, p) <= score_upper_bound(d), (d, p)
    # the bound is reached (not loose) where the pose explains everything
    assert score_upper_bound(0.7) == combined_score(0.7, 1.0) == combined_score(0.7, 3.0)
    assert np.isnan(score_upper_bound(float("nan")))  # never prunes anything


class FakeEstimator:
    """Pose score per detection from a table (by the mask's width, _group); counts the calls.
    ``bad``: masks whose estimate raises or is non-finite (no CSV row)."""

    def __init__(self, pose, bad=(), nonfinite=(), per_pass=None):
        self.pose, self.bad, self.nonfinite, self.calls = pose, set(bad), set(nonfinite), []
        if per_pass is not None:
            self.detections_per_pass = per_pass

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        i = int(mask.shape[1]) - 1  # the detection's index (_group)
        self.calls.append(i)
        if i in self.bad:
            raise RuntimeError("broken")
        t = np.array([np.nan if i in self.nonfinite else 0.0, 0.0, 500.0])
        return types.SimpleNamespace(R=np.eye(3), t=t, score=self.pose[i], timings={}, n_hypotheses=1)

    def estimate_many(self, reference, rgb, depth_mm, K, masks, bboxes=None):
        return [self.estimate(reference, rgb, depth_mm, K, m) for m in masks]


def _group(det_scores):
    """[(det, rank, reference, QueryDetection)] in rank order (descending score, ties in file order);
    detection i's mask is 1 x (i + 1) px (FakeEstimator reads i from it)."""
    order = sorted(range(len(det_scores)), key=lambda i: (-det_scores[i], i))
    return [
        (
            types.SimpleNamespace(score=det_scores[i], bbox=None),
            rank,
            None,
            QueryDetection(np.ones((1, i + 1), bool), score=det_scores[i]),
        )
        for rank, i in enumerate(order)
    ]


def _kept(det_scores, pose, keep, prune, **kw):
    """The rows the toolkit keeps (top_estimates of the rows in rank order): [(rank, score)]."""
    est = FakeEstimator(pose, **{"per_pass": 1, **kw})  # one detection per pass (OneViewAll on the CPU)
    res = proc._estimate_object(est, _group(det_scores), None, None, None, 0, 1, 0, 5, keep if prune else None)
    rows = []
    for rank in range(len(det_scores)):
        r = res[(5, rank)]
        if isinstance(r, dict):  # pruned
            continue
        s = proc._row_score(types.SimpleNamespace(score=sorted(det_scores, reverse=True)[rank]), r[0])
        if s is not None:
            rows.append((rank, s))
    kept = [rows[j] for j in top_estimates([s for _, s in rows], keep)]
    return kept, est.calls, res


@pytest.mark.parametrize("seed", range(40))
def test_pruning_keeps_the_rows_the_toolkit_keeps(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 8))
    keep = int(rng.integers(1, 3))
    # coarse values so that ties in the detector score and in the CSV score happen
    det = [float(x) for x in rng.choice([0.3, 0.5, 0.6, 0.8, 0.9, 1.0], n)]
    pose = {i: float(x) for i, x in enumerate(rng.choice([-0.2, 0.0, 0.3, 0.5, 0.9, 1.0, 1.2], n))}
    bad = set(rng.choice(n, int(rng.integers(0, 2)), replace=False).tolist())
    full, calls_full, _ = _kept(det, pose, keep, prune=False, bad=bad)
    pruned, calls, res = _kept(det, pose, keep, prune=True, bad=bad)
    assert pruned == full
    assert len(set(calls)) <= len(set(calls_full)) == n
    for r in res.values():
        if isinstance(r, dict):
            assert r["bound"] <= r["kept_min"]


def test_a_tie_with_the_kept_row_is_pruned_a_higher_bound_is_not():
    # rank 0: 0.9 ** 3 * 1.0; rank 1 (same detector score, later in the file) can at best tie: pruned
    kept, calls, res = _kept([0.9, 0.9, 0.95], {0: 0.5, 1: 1.0, 2: 1.0}, 1, prune=True)
    # rank order: 0.95 (index 2), 0.9 (index 0), 0.9 (index 1); rank 0 scores 0.95 ** 3
    assert calls == [2] and isinstance(res[(5, 1)], dict) and isinstance(res[(5, 2)], dict)
    assert kept == [(0, combined_score(0.95, 1.0))]
    # a pose score of 0.5 on the best detection leaves room (0.9 ** 3 > 0.95 ** 3 * 0.5): rank 1 is
    # estimated and scores 0.9 ** 3, which rank 2 (same detector score, later) can only tie: pruned
    kept, calls, res = _kept([0.9, 0.9, 0.95], {0: 1.0, 1: 1.0, 2: 0.5}, 1, prune=True)
    assert calls == [2, 0] and kept == [(1, combined_score(0.9, 1.0))] and isinstance(res[(5, 2)], dict)


def test_failed_estimates_do_not_count_as_kept():
    # the best detection fails (no row): the next one must be estimated, whatever its bound
    kept, calls, _ = _kept([0.9, 0.2, 0.1], {0: 1.0, 1: 1.0, 2: 1.0}, 1, prune=True, bad={0})
    assert calls == [0, 1] and kept == [(1, combined_score(0.2, 1.0))]
    kept, calls, _ = _kept([0.9, 0.2, 0.1], {0: 1.0, 1: 1.0, 2: 1.0}, 1, prune=True, nonfinite={0})
    assert calls == [0, 1] and kept == [(1, combined_score(0.2, 1.0))]


def test_inst_count_two_waits_for_two_rows_and_batches_after_the_first_pass():
    det = [0.9, 0.85, 0.5, 0.45, 0.4]
    pose = {0: 1.0, 1: 1.0, 2: 1.0, 3: 1.0, 4: 1.0}
    kept, calls, _ = _kept(det, pose, 2, prune=True)
    assert calls == [0, 1] and [k[0] for k in kept] == [0, 1]
    est = FakeEstimator({0: 0.1, 1: 0.1, 2: 1.0, 3: 1.0, 4: 0.0}, per_pass=8)
    proc._estimate_object(est, _group(det), None, None, None, 0, 1, 0, 5, 2)
    # first pass: the 2 rows needed anyway; then everything not prunable in one pass
    assert est.calls == [0, 1, 2, 3, 4]


@pytest.mark.slow
def test_run_prunes_only_in_the_target_task_and_keeps_the_kept_rows(mini_split, tmp_path, monkeypatch):
    """The mini-split run with a pose score per detection (oracle poses): --prune-detections on and
    off give the same kept rows (the toolkit's selection on the CSVs), and on estimates fewer."""
    import json

    from bop_toolkit_adapter import engine as engine_mod
    from bop_toolkit_adapter.run import cli as runcli
    from bop_toolkit_adapter.cli import main
    from bop_toolkit_adapter.formats.dataset import BopDataset
    from bop_toolkit_adapter.eval.selection import build_groups
    from bop_toolkit_adapter.references.provider import ReferenceProvider
    from bop_toolkit_adapter.formats.submission import read_csv

    ds = BopDataset("mini", mini_split.bop_path)

    class Oracle:
        def __init__(self):
            self.calls = 0

        def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
            self.calls += 1
            m = np.asarray(mask, bool)
            # a pose score that varies from detection to detection (mask area), in [0.3, 1.0]
            score = 0.3 + 0.7 * ((int(m.sum()) * 7919) % 1000) / 1000
            return types.SimpleNamespace(
                R=np.eye(3), t=np.array([0.0, 0.0, 400.0 + m.sum() % 97]), score=score, timings={}, n_hypotheses=1
            )

    est = Oracle()
    monkeypatch.setattr(runcli, "make_estimator", lambda config: est)
    monkeypatch.setattr(engine_mod, "available_cores", lambda: 1)
    monkeypatch.setattr(ReferenceProvider, "get", lambda self, obj_id, **kw: self.get_frame(obj_id))

    def run(name, *extra):
        out = tmp_path / name / "oneviewall_mini-test.csv"
        base = ["run", "--dataset", "mini", "--bop-path", str(ds.bop_path), "--detections", str(mini_split.detections)]
        base += ["--mode", "lightweight", "--out", str(out), "--quiet", "--no-resume", "--detections-per-object", "3"]
        est.calls = 0
        assert main(base + list(extra)) == 0
        return out, est.calls

    def kept_rows(csv):
        ests = read_csv(csv)
        groups, _ = build_groups(ds, ests, ds.targets())
        rows = [ests[i] for g in groups for i in g.est_idx]
        return [(e.scene_id, e.im_id, e.obj_id, e.score, e.R.tobytes(), e.t.tobytes()) for e in rows]

    on, n_on = run("on")
    off, n_off = run("off", "--prune-detections", "off")
    assert kept_rows(on) == kept_rows(off) and len(kept_rows(on)) > 0
    assert n_on < n_off and len(read_csv(on)) < len(read_csv(off))
    assert json.loads(on.with_name("oneviewall_mini-test_run.json").read_text())["n_pruned"] == n_off - n_on
    det_task, _ = run("det", "--task", "detection")
    assert json.loads(det_task.with_name("oneviewall_mini-test_run.json").read_text())["n_pruned"] == 0


def test_the_evidence_gate_keeps_the_bound():
    """With the evidence selection the CSV score is det ** 3 * clip(gate): still never above the bound."""
    rng = np.random.default_rng(1)
    for d, g in zip(rng.uniform(-0.5, 1.5, 5000), np.concatenate([rng.uniform(-0.2, 1.2, 4997), [np.nan, 1.0, 0.0]])):
        assert combined_score(d, 0.3, gate=g) <= score_upper_bound(d)
    assert combined_score(0.5, 0.1, gate=0.8) == 0.5**3 * 0.8 and combined_score(0.5, 0.9, gate=float("nan")) == 0.0
