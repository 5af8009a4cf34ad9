"""The run over BOP targets: detection selection, skips, determinism, interruption + resume, CLI."""

from __future__ import annotations

import json
import types
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from bop_toolkit_adapter import run as runmod
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.formats.detections import Detection, rle_encode, write_detections
from bop_toolkit_adapter.errors import BopInputError
from bop_toolkit_adapter.references.provider import ReferenceProvider
from bop_toolkit_adapter.formats.submission import read_csv

H, W = 48, 64
K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])


def _patch(gt_id):
    m = np.zeros((H, W), bool)
    m[4 + 14 * gt_id : 14 + 14 * gt_id, 6 + 8 * gt_id : 18 + 8 * gt_id] = True
    return m


def write_split(root: Path, split: str, images: dict[int, list[int]], seed=0):
    """images {im_id: [obj_id per instance]}; instance k = a patch at 400 + 50 k mm, visib 0.9 - 0.2 k."""
    rng = np.random.default_rng(seed)
    d = root / split / "000001"
    for sub in ("rgb", "depth", "mask_visib"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    cam, gt, info = {}, {}, {}
    for im_id, objs in images.items():
        depth = np.zeros((H, W), np.uint16)
        cam[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0}
        gt[str(im_id)], info[str(im_id)] = [], []
        for k, obj_id in enumerate(objs):
            m = _patch(k)
            depth[m] = 400 + 50 * k
            iio.imwrite(d / "mask_visib" / f"{im_id:06d}_{k:06d}.png", (m * 255).astype(np.uint8))
            gt[str(im_id)].append(
                {"obj_id": obj_id, "cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [0.0, 0.0, 400.0 + 50 * k]}
            )
            info[str(im_id)].append(
                {
                    "visib_fract": 0.9 - 0.2 * k,
                    "px_count_visib": int(m.sum()),
                    "bbox_visib": [6 + 8 * k, 4 + 14 * k, 12, 10],
                }
            )
        iio.imwrite(d / "rgb" / f"{im_id:06d}.png", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        iio.imwrite(d / "depth" / f"{im_id:06d}.png", depth)
    (d / "scene_camera.json").write_text(json.dumps(cam))
    (d / "scene_gt.json").write_text(json.dumps(gt))
    (d / "scene_gt_info.json").write_text(json.dumps(info))


@pytest.fixture
def syn(tmp_path):
    """A 4-image synthetic dataset 'syn' (objects 1, 2, 3) with a train split holding objects 1 and 2
    only, and a detection file with the bad cases the run must report."""
    root = tmp_path / "bop" / "syn"
    root.mkdir(parents=True)
    (root / "dataset_params.json").write_text(json.dumps({"obj_ids": [1, 2, 3], "im_size": [W, H]}))
    test_images = {0: [1, 2], 1: [2, 1], 2: [1, 3], 3: [1, 2]}
    write_split(root, "test", test_images)
    write_split(root, "train", {10: [1, 2]}, seed=1)
    targets = [
        {"scene_id": 1, "im_id": i, "obj_id": o, "inst_count": 1} for i, objs in test_images.items() for o in objs
    ]
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    dets = []
    for im_id, objs in test_images.items():
        for k, obj_id in enumerate(objs):
            if (im_id, obj_id) == (1, 1):
                continue  # a target with no detection
            dets.append(Detection.from_mask(1, im_id, obj_id, 0.9 - 0.1 * k, _patch(k), time=0.25))
    dets.append(Detection.from_mask(1, 0, 1, 0.2, _patch(1), time=0.25))  # lower-scored duplicate: not used
    # image 1, object 2: the top-scored detection has an empty mask -> skipped (the one below is not tried)
    dets.append(Detection(1, 1, 2, 0.99, (0.0, 0.0, 1.0, 1.0), 0.25, rle_encode(np.zeros((H, W), bool))))
    # image 3, object 1: a mask where the depth is 0
    no_depth = np.zeros((H, W), bool)
    no_depth[40:46, 50:60] = True
    dets.append(Detection.from_mask(1, 3, 1, 0.95, no_depth, time=0.25))
    det_path = tmp_path / "dets.json"
    write_detections(det_path, dets)
    return types.SimpleNamespace(bop=tmp_path / "bop", root=root, dets=det_path, tmp=tmp_path)


class FakeEstimator:
    """Deterministic given the torch seed: t = the mask's mean back-projected point; R = exp of a
    random rotation vector (from torch.rand, so the run's per-detection reseeding is exercised)."""

    def __init__(self, interrupt_after: int | None = None):
        self.calls = 0
        self.interrupt_after = interrupt_after

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        if self.interrupt_after is not None and self.calls >= self.interrupt_after:
            raise KeyboardInterrupt
        self.calls += 1
        v, u = np.nonzero(mask & (depth_mm > 0))
        z = depth_mm[v, u]
        t = np.array([((u - K[0, 2]) * z / K[0, 0]).mean(), ((v - K[1, 2]) * z / K[1, 1]).mean(), z.mean()])
        w = (torch.rand(3, dtype=torch.float64) - 0.5).numpy()
        import cv2

        R = cv2.Rodrigues(w)[0]
        return types.SimpleNamespace(
            R=R,
            t=t,
            score=float(w.sum()),
            n_hypotheses=1,
            timings={"projection": 0.001, "refinement": 0.002, "scoring": 0.003},
        )


class FrameProvider(ReferenceProvider):
    """The real provider, handing back the frame itself (the fake estimator needs no Reference)."""

    def get(self, obj_id, **kw):
        return self.get_frame(obj_id)


def _run(syn, out, estimator=None, detections=None, **kw):
    ds = BopDataset("syn", syn.bop)
    dets = runmod.load_detections_arg(str(syn.dets) if detections is None else detections)
    keys = sorted({(t.scene_id, t.im_id) for t in ds.targets()})
    refs = FrameProvider("auto", ds, exclude_images=keys)
    kw.setdefault("per_object", 1)  # these tests pin the inst_count selection (K = 1); test_detection_task: K > 1
    return runmod.run(
        ds,
        dets,
        refs,
        estimator or FakeEstimator(),
        out,
        progress=False,
        seed=3,
        fingerprint={"mode": "fake"},
        log=lambda *a: None,
        **kw,
    )


def _rows(path):
    return [(e.scene_id, e.im_id, e.obj_id, e.score, e.R.tolist(), e.t.tolist()) for e in read_csv(path)]


def test_selection_and_reported_skips(syn):
    (syn.root / "test" / "000001" / "rgb" / "000002.png").unlink()  # image 2 unusable
    res = _run(syn, syn.tmp / "out" / "fake_syn-test.csv")
    rows = _rows(res.out_csv)
    # image 0: objects 1, 2 (the duplicate of obj 1 with score 0.2 is not taken); image 1: obj 2's top
    # detection is empty -> skipped, obj 1 had none; image 2 unusable; image 3: obj 1 no depth, obj 2 ok
    assert [(r[1], r[2]) for r in rows] == [(0, 1), (0, 2), (3, 2)]
    # the CSV score: det_score ** 3 * clip(pose_score, 0, 1) (run.scoring); both parts in the cache
    cached = sorted(
        (r.im_id, e["obj_id"], e["det_score"], e["pose_score"]) for r in res.records.values() for e in r.estimates
    )
    assert [c[2] for c in cached] == pytest.approx([0.9, 0.8, 0.8])
    assert [r[3] for r in rows] == pytest.approx([d**3 * min(max(p, 0.0), 1.0) for *_, d, p in cached], abs=1e-6)
    t0 = np.array(rows[0][5])
    np.testing.assert_allclose(t0, [(11.5 - 31.5) * 4.0, (8.5 - 23.5) * 4.0, 400.0])  # mask centre at 400 mm
    reasons = {(s["im_id"], s["obj_id"]): s["reason"] for s in res.skips}
    classes = {(s["im_id"], s["obj_id"]): s["class"] for s in res.skips}
    # a reason about a detection names the detections file, its line and the entry index
    dets_file = str(syn.tmp / "dets.json")
    assert reasons[(1, 2)].startswith(f"{dets_file}:") and reasons[(1, 2)].endswith(": empty mask")
    assert reasons[(3, 1)].endswith(": no valid depth in the mask") and ": entry " in reasons[(3, 1)]
    assert classes[(1, 2)] == "empty mask" and classes[(3, 1)] == "no valid depth"
    assert reasons[(2, None)].startswith("image unusable") and "image 2" in reasons[(2, None)]
    assert [(n["im_id"], n["obj_id"]) for n in res.no_detection] == [(1, 1)]
    rep = json.loads((syn.tmp / "out" / "fake_syn-test_skips.json").read_text())
    assert rep["counts"] == {"empty mask": 1, "no valid depth": 1, "image unusable": 1}
    md = (syn.tmp / "out" / "fake_syn-test_skips.md").read_text()
    assert "| 1 | 3 | 1 | " in md and ": no valid depth in the mask |" in md
    assert "| object | images | first images |" in md and "| 1 | 1 | 1/1 |" in md  # target without a detection
    # time = estimation wall time + the detector's 0.25 s, the same on every row of an image
    ests = read_csv(res.out_csv)
    assert ests[0].time == ests[1].time and 0.25 < ests[0].time < 1.0


def test_object_without_reference_is_skipped(syn):
    res = _run(syn, syn.tmp / "fake_syn-test.csv")
    # object 3 (image 2) has no instance in the train split
    s = [s for s in res.skips if s["obj_id"] == 3]
    assert len(s) == 1 and s[0]["im_id"] == 2 and s[0]["reason"].startswith("no reference for object 3")
    assert "train" in s[0]["reason"]


def test_same_input_twice_gives_same_csv(syn):
    a = _run(syn, syn.tmp / "a" / "fake_syn-test.csv")
    b = _run(syn, syn.tmp / "b" / "fake_syn-test.csv")
    assert _rows(a.out_csv) == _rows(b.out_csv) and len(_rows(a.out_csv)) == 4


def test_interrupt_then_resume_gives_same_csv(syn):
    full = _run(syn, syn.tmp / "full" / "fake_syn-test.csv")
    out = syn.tmp / "part" / "fake_syn-test.csv"
    with pytest.raises(KeyboardInterrupt):
        _run(syn, out, estimator=FakeEstimator(interrupt_after=2))  # Ctrl-C on the first call of image 2
    partial = _rows(out)
    assert [(r[1], r[2]) for r in partial] == [(0, 1), (0, 2)]  # finished image kept, CSV valid
    summary = json.loads((out.parent / "fake_syn-test_run.json").read_text())
    assert summary["interrupted"] is True and summary["n_images"] == 2  # images 0 and 1
    est = FakeEstimator()
    _run(syn, out, estimator=est)
    assert est.calls == 2  # images 2 and 3 only (image 1 has nothing estimable), image 0 not redone
    assert _rows(out) == _rows(full.out_csv)


def test_resume_from_an_old_layout_cache_gives_the_same_outputs(syn):
    """A cache of the same version and fingerprint written before ``pruned``, a skip's ``class`` and
    the estimates' det_score / pose_score / n_hypotheses existed (a skip whose message older code
    wrote loses its class; one that names its file keeps it): nothing is redone, the CSV and the
    skip counts are those of a fresh run, and every record reads back as the line it was."""
    from bop_toolkit_adapter.integrity.skips import legacy_reason

    full = _run(syn, syn.tmp / "full" / "fake_syn-test.csv")
    out = syn.tmp / "old" / "fake_syn-test.csv"
    _run(syn, out)
    cache = runmod.cache_path(out)
    header, *lines = cache.read_text().splitlines()
    old = []
    for line in lines:
        rec = json.loads(line)
        rec.pop("pruned")
        for s in rec["skips"]:
            if legacy_reason(s["reason"]).value == s["class"]:
                s.pop("class")
        for e in rec["estimates"]:
            for k in ("det_score", "pose_score", "n_hypotheses"):
                e.pop(k)
        old.append(json.dumps(rec))
    cache.write_text("\n".join([header, *old]) + "\n")
    first_csv = out.read_bytes()
    out.unlink()
    est = FakeEstimator()
    res = _run(syn, out, estimator=est)
    assert est.calls == 0 and _rows(out) == _rows(full.out_csv)
    assert out.read_bytes() == first_csv  # the time column (wall times) too: the cached one
    skips = {p: json.loads(p.with_name("fake_syn-test_skips.json").read_text()) for p in (out, full.out_csv)}
    assert skips[out]["counts"] == skips[full.out_csv]["counts"] and skips[out]["counts"]
    where = [[(s["im_id"], s["obj_id"], s["reason"]) for s in skips[p]["skips"]] for p in (out, full.out_csv)]
    assert where[0] == where[1]
    assert any("class" not in s for line in old for s in json.loads(line)["skips"])
    assert [json.dumps(r.to_json()) for r in res.records.values()] == old
    assert cache.read_text().splitlines()[1:] == old  # the resume wrote nothing into it


def test_truncated_cache_line_is_ignored_and_other_settings_refused(syn):
    out = syn.tmp / "c" / "fake_syn-test.csv"
    _run(syn, out)
    cache = runmod.cache_path(out)
    lines = cache.read_text().splitlines()
    cache.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])  # killed mid-write
    est = FakeEstimator()
    _run(syn, out, estimator=est)
    assert est.calls == 1  # only the last image is redone
    assert len(_rows(out)) == 4
    ds = BopDataset("syn", syn.bop)
    with pytest.raises(BopInputError, match="other settings.*mode: 'fake' -> 'other'"):
        runmod.run(
            ds,
            "gt",
            FrameProvider("auto", ds),
            FakeEstimator(),
            out,
            progress=False,
            fingerprint={"mode": "other"},
            log=lambda *a: None,
        )


def test_gt_detections_oracle(syn):
    res = _run(syn, syn.tmp / "gt" / "fake_syn-test.csv", detections="gt")
    rows = _rows(res.out_csv)
    assert len(rows) == 7  # every target except object 3 (no reference)
    first = min(res.records.items())[1].estimates[0]
    assert first["det_score"] == pytest.approx(0.9)  # detection score = visib_fract
    assert rows[0][3] == pytest.approx(0.9**3 * min(first["pose_score"], 1.0), abs=1e-6)


def test_select_detections_and_images():
    dets = [types.SimpleNamespace(obj_id=o, score=s) for o, s in [(1, 0.5), (1, 0.9), (2, 0.3), (1, 0.9), (4, 1.0)]]
    sel, missing = runmod.select_detections(dets, {1: 2, 2: 1, 3: 1})
    assert [(d.obj_id, d.score) for d in sel] == [(1, 0.9), (1, 0.9), (2, 0.3)] and sel[0] is dets[1]
    assert missing == [3]
    assert runmod.parse_images("3, 2/5") == [(None, 3), (2, 5)]
    keys = {(2, 3): {}, (2, 5): {}, (2, 7): {}}
    assert runmod.select_images(keys, [(None, 3), (2, 5)]) == [(2, 3), (2, 5)]
    assert runmod.select_images(keys, None, 2) == [(2, 3), (2, 5)]
    with pytest.raises(BopInputError, match="no BOP19 target in image"):
        runmod.select_images(keys, [(None, 4)])
    with pytest.raises(BopInputError, match="'x'"):
        runmod.parse_images("x")


@pytest.mark.slow
def test_cli_end_to_end_with_the_method(syn):
    """The real pipeline (lightweight mode) through the CLI on the synthetic split; run twice -> same CSV."""
    from bop_toolkit_adapter.cli import main

    torch.set_num_threads(1)
    outs = []
    for name in ("x", "y"):
        out = syn.tmp / name / "oneviewall_syn-test.csv"
        rc = main(
            [
                "run",
                "--dataset",
                "syn",
                "--bop-path",
                str(syn.bop),
                "--detections",
                str(syn.dets),
                "--references",
                "auto",
                "--mode",
                "lightweight",
                "--out",
                str(out),
                "--quiet",
                "--detections-per-object",
                "1",
            ]
        )
        assert rc == 0
        outs.append(_rows(out))
    assert outs[0] == outs[1] and [(r[1], r[2]) for r in outs[0]] == [(0, 1), (0, 2), (2, 1), (3, 2)]
    for r in outs[0]:
        R = np.array(r[4])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert 300 < r[5][2] < 600  # depth of the patches (400-450 mm)


# -- inputs checked for meaning: each bad input is one skip, of its exact class, one line naming the file


def _skips_of(res, cls):
    return [s for s in res.skips if s.get("class") == cls]


def test_meaningless_intrinsics_skip_their_image_naming_the_field(syn):
    cam_path = syn.root / "test" / "000001" / "scene_camera.json"
    cam = json.loads(cam_path.read_text())
    cam["2"]["cam_K"][0] = -100.0  # a negative focal length mirrors the image: t_x would flip sign
    cam["0"]["cam_K"][2] = 1000.0  # principal point far right of a 64 px wide image
    cam_path.write_text(json.dumps(cam))
    res = _run(syn, syn.tmp / "out" / "m_syn-test.csv")
    bad = sorted(_skips_of(res, "bad intrinsics"), key=lambda s: s["im_id"])
    assert [s["im_id"] for s in bad] == [0, 2]
    assert all(str(cam_path) in s["reason"] and "\n" not in s["reason"] for s in bad)
    assert "field '0.cam_K'" in bad[0]["reason"] and "cx, cy) = (1000, 23.5)" in bad[0]["reason"]
    assert "field '2.cam_K'" in bad[1]["reason"] and "fx = -100" in bad[1]["reason"]
    assert {e.im_id for e in read_csv(res.out_csv)} == {3}  # the others are estimated (image 1 has no usable mask)


def test_unknown_category_and_wrong_size_mask_are_reported_with_file_line_entry(syn):
    dets = json.loads(syn.dets.read_text())
    extra = dict(dets[0], category_id=7)  # no object of 'syn' (1, 2, 3)
    small = Detection.from_mask(1, 3, 2, 0.999, np.ones((H - 1, W), bool), time=0.25)
    path = syn.tmp / "dets_bad.json"
    write_detections(path, [])
    path.write_text(json.dumps(dets + [extra, json.loads(_detections_json(small))[0]]))
    res = _run(syn, syn.tmp / "out" / "u_syn-test.csv", detections=str(path))
    unknown = _skips_of(res, "unknown object")
    assert len(unknown) == 1 and unknown[0]["obj_id"] == 7 and unknown[0]["im_id"] == dets[0]["image_id"]
    assert str(path) in unknown[0]["reason"] and f"entry {len(dets)}" in unknown[0]["reason"]
    size = _skips_of(res, "mask size mismatch")
    assert len(size) == 1 and (size[0]["im_id"], size[0]["obj_id"]) == (3, 2)
    assert str(path) in size[0]["reason"] and f"entry {len(dets) + 1}" in size[0]["reason"]
    assert f"mask is {W}x{H - 1}, image is {W}x{H}" in size[0]["reason"] and "\n" not in size[0]["reason"]
    counts = json.loads(res.out_csv.with_name("u_syn-test_skips.json").read_text())
    assert "unknown object" in json.dumps(counts) and "mask size mismatch" in json.dumps(counts)


def _detections_json(det) -> str:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "d.json"
        write_detections(p, [det])
        return p.read_text()


def test_unreadable_depth_is_one_line_naming_the_file(syn):
    depth_path = syn.root / "test" / "000001" / "depth" / "000003.png"
    depth_path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)  # a PNG signature, then nothing readable
    res = _run(syn, syn.tmp / "out" / "d_syn-test.csv")
    (s,) = _skips_of(res, "image unusable")
    assert s["im_id"] == 3 and str(depth_path) in s["reason"] and "\n" not in s["reason"]
    assert "pip install" not in s["reason"]


def test_skip_class_comes_from_the_class_not_the_words():
    from bop_toolkit_adapter.run.records import skip_counts
    from bop_toolkit_adapter.integrity.skips import Skip, SkipReason

    worker = Skip(SkipReason.WORKER_FAILURE, "worker failure: 3 tries; last: ValueError: no mask here").record()
    old_cache = {"obj_id": 1, "reason": "estimation failed: RuntimeError: empty mask"}  # no class: by its start
    assert skip_counts([worker, old_cache]) == {"worker failure": 1, "estimation failed": 1}


def test_set_changes_a_config_field_and_a_wrong_one_is_one_line(syn, capsys):
    """``--set FIELD=VALUE`` reaches the method's PipelineConfig (recorded in the run's config) and a
    field the config does not have is refused before any work: exit 2, one line naming it."""
    from bop_toolkit_adapter.cli import main

    base = ["run", "--dataset", "syn", "--bop-path", str(syn.bop), "--detections", str(syn.dets)]
    base += ["--references", "auto", "--mode", "lightweight", "--quiet", "--max-images", "1"]
    out = syn.tmp / "bad" / "oneviewall_syn-test.csv"
    assert main(base + ["--out", str(out), "--set", "mask_gate_radius=1"]) == 2
    err = capsys.readouterr().err
    assert err.splitlines() == ["error: --set 'mask_gate_radius=1': PipelineConfig has no field 'mask_gate_radius'"]
    assert not out.exists()
    out = syn.tmp / "ok" / "oneviewall_syn-test.csv"
    assert main(base + ["--out", str(out), "--set", "keep_min=4", "--set", "mask_refit=True"]) == 0
    cfg = json.loads(out.with_name("oneviewall_syn-test_run.json").read_text())["run"]["config"]
    assert cfg["keep_min"] == 4 and cfg["mask_refit"] is True
