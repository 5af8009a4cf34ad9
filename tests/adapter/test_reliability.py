"""Run integrity under faults and bad input: every case gives a clear message, the right
exit code, keeps finished work and mixes nothing.

The driver is exercised through the CLI (``main(["run", ...])``, in-process, or a subprocess where
two processes are the point) on a copy of the generated mini-split. The estimator is replaced by a
deterministic fake (t = centre of the mask's back-projected points, R = I; it receives the checked
reference frame instead of a method Reference) except in the SIGTERM / kill -9 test and the
long-run test, which run the real method: what is checked here is the driver, not the method.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from bop_toolkit_adapter import engine as engine_mod
from bop_toolkit_adapter.run import cli as runcli
from bop_toolkit_adapter.cli import main
from bop_toolkit_adapter.errors import BopInputError
from bop_toolkit_adapter.integrity.runcache import cache_path
from bop_toolkit_adapter.integrity.runlock import lock_path

REPO = Path(__file__).resolve().parents[2]


class FakeEstimator:
    """R = I, t = the mean back-projected point of the mask (mm); counts its calls."""

    def __init__(self, R=None, on_first_call=None):
        self.calls = 0
        self.R = np.eye(3) if R is None else np.asarray(R, float)
        self.on_first_call = on_first_call

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        if self.calls == 0 and self.on_first_call is not None:
            self.on_first_call()
        self.calls += 1
        v, u = np.nonzero(mask & (depth_mm > 0))
        z = depth_mm[v, u].astype(np.float64)
        t = np.array([((u - K[0, 2]) * z / K[0, 0]).mean(), ((v - K[1, 2]) * z / K[1, 1]).mean(), z.mean()])
        return types.SimpleNamespace(R=self.R, t=t, score=1.0, n_hypotheses=1, timings={})


@pytest.fixture
def mini(mini_split, tmp_path, monkeypatch):
    """A private copy of the mini-split (8 test images, 4 objects each) and a fake estimator that
    every CLI run in this process uses (``mini.est``; replace it with ``mini.use(est)``)."""
    bop = tmp_path / "bop"
    shutil.copytree(mini_split.root, bop / "mini")
    dets = tmp_path / "dets.json"
    shutil.copy(mini_split.detections, dets)
    ns = types.SimpleNamespace(
        bop=bop,
        root=bop / "mini",
        dets=dets,
        tmp=tmp_path,
        out=tmp_path / "res" / "fake_mini-test.csv",
        est=FakeEstimator(),
    )

    def use(est):
        ns.est = est

    ns.use = use
    monkeypatch.setattr(runcli, "make_estimator", lambda config: ns.est)
    # the fake estimator lives in this process: the default engine must not fork workers (the
    # default width is the cores of this process, 2 or more on most machines)
    monkeypatch.setattr(engine_mod, "available_cores", lambda: 1)
    # the fake needs no method Reference: hand it the frame (loaded and checked as usual), which
    # saves building four References per run
    from bop_toolkit_adapter.references.provider import ReferenceProvider

    monkeypatch.setattr(ReferenceProvider, "get", lambda self, obj_id, **kw: self.get_frame(obj_id))
    return ns


def argv(m, out=None, *extra, detections=None, mode="lightweight"):
    return [
        "run",
        "--dataset",
        "mini",
        "--bop-path",
        str(m.bop),
        "--detections",
        str(detections or m.dets),
        "--mode",
        mode,
        "--out",
        str(out or m.out),
        "--quiet",
        "--detections-per-object",
        "1",
        *extra,
    ]  # one estimate per target: the counts below (K > 1: test_detection_task)


def cli(args, capsys):
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def scene_dir(m):
    return m.root / "test" / "000001"


def csv_rows(path):
    return Path(path).read_text().splitlines()[1:]


def poses(data: bytes):
    """The rows without the time column (wall time differs between runs)."""
    return [r.rsplit(",", 1)[0] for r in data.decode().splitlines()]


def images_in(path):
    return sorted({int(r.split(",")[1]) for r in csv_rows(path)})


def skips_md(out):
    return Path(out).with_name(Path(out).stem + "_skips.md").read_text()


# --------------------------------------------------------------------------------------------
# 1. exclusive output
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_second_run_at_once_is_refused_and_first_run_is_intact(mini, capsys):
    """A second CLI process (standard mode, --no-resume, same --out) started while the first runs:
    refused at once naming the first, which finishes with a complete, valid CSV."""
    second = {}

    def start_second():
        p = subprocess.run(
            [sys.executable, "-m", "bop_toolkit_adapter.cli", *argv(mini, None, "--no-resume", mode="standard")],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=300,
        )
        second.update(rc=p.returncode, err=p.stderr)

    mini.use(FakeEstimator(on_first_call=start_second))
    rc, out, err = cli(argv(mini), capsys)
    assert second["rc"] == 2
    assert "another run is writing these outputs" in second["err"] and f"pid {os.getpid()}" in second["err"]
    assert "another --out" in second["err"] and "kill" in second["err"]
    assert rc == 0 and len(images_in(mini.out)) == 8  # the first run was neither truncated nor mixed
    header = json.loads(cache_path(mini.out).read_text().splitlines()[0])
    assert header["run"]["mode"] == "lightweight" and len(cache_path(mini.out).read_text().splitlines()) == 9
    assert not lock_path(mini.out).exists()  # released at the end


def test_stale_lock_of_a_killed_run_is_taken_over(mini, capsys):
    mini.out.parent.mkdir(parents=True)
    code = (
        "import sys, time; from bop_toolkit_adapter.integrity.runlock import RunLock; "
        f"RunLock({str(mini.out)!r}, command='the killed run').acquire(); print('locked', flush=True); "
        "time.sleep(120)"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert p.stdout.readline().strip() == "locked"
    rc, out, err = cli(argv(mini), capsys)  # refused while the holder lives
    assert rc == 2 and f"pid {p.pid}" in err and "the killed run" in err
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert lock_path(mini.out).exists()  # kill -9 leaves the file behind
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0, err
    assert "took over a stale lock" in out and f"pid {p.pid}" in out
    assert len(images_in(mini.out)) == 8 and not lock_path(mini.out).exists()


# --------------------------------------------------------------------------------------------
# 2. fingerprint: contents, not paths
# --------------------------------------------------------------------------------------------


def test_replaced_detections_file_refuses_resume(mini, capsys):
    rc, _, _ = cli(argv(mini), capsys)
    assert rc == 0
    before = mini.out.read_bytes(), cache_path(mini.out).read_bytes()
    dets = json.loads(mini.dets.read_text())
    for d in dets:
        d["score"] = round(d["score"] * 0.5, 6)
    mini.dets.write_text(json.dumps(dets))  # same path, other contents
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 2
    assert "inputs.detections.sha256" in err and "--no-resume" in err and "another --out" in err
    assert (mini.out.read_bytes(), cache_path(mini.out).read_bytes()) == before  # nothing lost or mixed
    rc, out, err = cli(argv(mini, None, "--no-resume"), capsys)
    assert rc == 0
    recs = [json.loads(ln) for ln in cache_path(mini.out).read_text().splitlines()[1:]]
    scores = {round(e["det_score"], 6) for r in recs for e in r["estimates"]}
    assert scores and scores <= {round(float(d["score"]), 6) for d in dets}  # only the new file's scores


def test_other_config_refuses_resume_field_by_field(mini, capsys):
    assert cli(argv(mini), capsys)[0] == 0
    rc, out, err = cli(argv(mini, mode="standard"), capsys)
    assert rc == 2 and "mode: 'lightweight' -> 'standard'" in err and "config.mode" in err
    fp = json.loads(mini.out.with_name("fake_mini-test_run.json").read_text())["run"]
    assert fp["config"]["mode"] == "lightweight" and "coarse_steps" in fp["config"]  # asdict(PipelineConfig)
    assert fp["code"]["version"] and "dirty" in fp["code"]
    assert any(k.endswith("scene_camera.json") for k in fp["inputs"]["dataset"])
    assert fp["inputs"]["references"]["kind"] == "auto" and fp["inputs"]["references"]["files"]


def test_replaced_weights_refuse_resume(mini, capsys):
    w = mini.tmp / "weights"
    w.mkdir()
    (w / "refiner.pt").write_bytes(b"first")
    assert cli(argv(mini, None, "--weights", str(w)), capsys)[0] == 0
    (w / "refiner.pt").write_bytes(b"second")
    rc, out, err = cli(argv(mini, None, "--weights", str(w)), capsys)
    assert rc == 2 and "inputs.weights.refiner.pt" in err


def test_subset_run_resumes_into_the_full_run(mini, capsys):
    assert cli(argv(mini, None, "--max-images", "3"), capsys)[0] == 0
    est = FakeEstimator()
    mini.use(est)
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0 and "resuming: 3 of 8 images already done" in out
    assert est.calls == 5 * 4 and len(images_in(mini.out)) == 8
    fp = json.loads(mini.out.with_name("fake_mini-test_run.json").read_text())["run"]
    assert set(fp["inputs"]["references"]["choice"]) == {"1", "2", "3", "4"}  # the auto frames, recorded


def test_changed_image_file_is_recomputed(mini, capsys):
    assert cli(argv(mini), capsys)[0] == 0
    full = mini.out.read_bytes()
    rgb = scene_dir(mini) / "rgb" / "000003.png"
    data = rgb.read_bytes()
    import imageio.v3 as iio

    img = iio.imread(rgb)
    img[0, 0] = 255 - img[0, 0]
    iio.imwrite(rgb, img)
    est = FakeEstimator()
    mini.use(est)
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0 and "image files of scene 1 image 3 changed" in out
    assert 0 < est.calls <= 4  # that image only
    rgb.write_bytes(data)
    assert poses(mini.out.read_bytes()) == poses(full)  # the fake ignores colours: same poses


# --------------------------------------------------------------------------------------------
# 3. validation at the grain of the fault
# --------------------------------------------------------------------------------------------


def test_bad_detection_entries_cost_those_entries_only(mini, capsys):
    dets = json.loads(mini.dets.read_text())
    bad = {}
    for i, change in enumerate(
        [
            lambda d: d.update(bbox=[300, 200, 100, 100]),  # outside 320 x 240
            lambda d: d["bbox"].__setitem__(2, -5),  # negative width
            lambda d: d["segmentation"].update(counts=[]),  # empty counts
            lambda d: d.update(score=float("nan")),
        ]
    ):  # NaN score
        idx = [j for j, d in enumerate(dets) if d["image_id"] == i][0]
        change(dets[idx])
        bad[idx] = i
    mini.dets.write_text(json.dumps(dets))  # NaN is written as the JSON extension NaN
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0, err
    md = skips_md(mini.out)
    for idx in bad:
        assert f"{mini.dets}" in md and f"entry {idx}:" in md
    assert "lies outside the 320 x 240 image" in md and "negative width" in md
    assert "run lengths sum to 0" in md and "'score' must be a finite number" in md
    assert "bad detection entry 4" in out  # the summary line counts them
    assert len(images_in(mini.out)) == 8 and len(csv_rows(mini.out)) >= 28  # the rest is estimated


def test_nan_in_one_cam_K_costs_that_image_only(mini, capsys):
    path = scene_dir(mini) / "scene_camera.json"
    cam = json.loads(path.read_text())
    cam["2"]["cam_K"][0] = float("nan")
    path.write_text(json.dumps(cam))
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0, err
    assert images_in(mini.out) == [0, 1, 3, 4, 5, 6, 7]
    assert "| 1 | 2 | - | image unusable:" in skips_md(mini.out) and "2.cam_K' has NaN" in skips_md(mini.out)


def test_every_image_unusable_exits_1_with_the_reason(mini, capsys):
    path = scene_dir(mini) / "scene_camera.json"
    cam = json.loads(path.read_text())
    for v in cam.values():
        v["cam_K"][4] = float("nan")
    path.write_text(json.dumps(cam))
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 1 and "nothing was estimated" in err and "_skips.md" in err
    assert "run: 0 estimates on 8 images" in out and "image unusable 8" in out


def test_unreadable_image_costs_that_image_only(mini, capsys):
    (scene_dir(mini) / "depth" / "000005.png").write_bytes(b"not a png")
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0 and 5 not in images_in(mini.out) and len(images_in(mini.out)) == 7
    assert "cannot read image" in skips_md(mini.out) and "000005.png" in skips_md(mini.out)


def test_estimator_failure_costs_that_detection_only(mini, capsys):
    class Failing(FakeEstimator):
        def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
            if self.calls == 5:
                self.calls += 1
                raise RuntimeError("CUDA out of memory (simulated)")
            return super().estimate(reference, rgb, depth_mm, K, mask, bbox)

    mini.use(Failing())
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0 and len(csv_rows(mini.out)) == 31 and "estimation failed 1" in out
    assert "estimation failed: RuntimeError: CUDA out of memory (simulated)" in skips_md(mini.out)


def _export_references(m) -> Path:
    """The automatic reference frames of the mini-split as a folder of obj_XXXXXX/ single frames."""
    import imageio.v3 as iio

    from bop_toolkit_adapter.formats.dataset import BopDataset
    from bop_toolkit_adapter.references.provider import ReferenceProvider

    ds = BopDataset("mini", m.bop)
    prov = ReferenceProvider("auto", ds)
    root = m.tmp / "refs"
    for obj_id in ds.params.obj_ids:
        f = prov.get_frame(obj_id)
        d = root / f"obj_{obj_id:06d}"
        d.mkdir(parents=True)
        iio.imwrite(d / "rgb.png", f.rgb)
        iio.imwrite(d / "depth.png", np.round(f.depth_mm).astype(np.uint16))
        iio.imwrite(d / "mask.png", (f.mask * 255).astype(np.uint8))
        (d / "frame.json").write_text(
            json.dumps(
                {
                    "cam_K": f.K.ravel().tolist(),
                    "depth_scale": 1.0,
                    "cam_R_m2c": f.R_m2c.ravel().tolist(),
                    "cam_t_m2c": f.t_m2c.tolist(),
                    "obj_id": obj_id,
                }
            )
        )
    return root


def test_sheared_reference_rotation_costs_that_object(mini, capsys):
    refs = _export_references(mini)
    fj = refs / "obj_000003" / "frame.json"
    meta = json.loads(fj.read_text())
    R = np.asarray(meta["cam_R_m2c"]).reshape(3, 3) @ np.array([[1, 0.45, 0], [0, 1, 0], [0, 0, 1.0]])
    R /= np.cbrt(np.linalg.det(R))  # det 1, but sheared
    meta["cam_R_m2c"] = R.ravel().tolist()
    fj.write_text(json.dumps(meta))
    rc, out, err = cli(argv(mini, None, "--references", str(refs)), capsys)
    assert rc == 0, err
    objs = {int(r.split(",")[2]) for r in csv_rows(mini.out)}
    assert objs == {1, 2, 4}  # object 3 refused, not projected to some rotation
    skips = json.loads(mini.out.with_name("fake_mini-test_skips.json").read_text())["skips"]
    reasons = {s["reason"] for s in skips if s["obj_id"] == 3}
    assert len(reasons) == 1 and len([s for s in skips if s["obj_id"] == 3]) == 8  # every image, read once
    reason = reasons.pop()
    assert reason.startswith("reference unusable") and "obj_000003" in reason
    assert "cam_R_m2c is not a rotation (max |R^T R - I| = 0.45 > 0.02" in reason
    assert {s["obj_id"] for s in skips} == {3}


def test_missing_depth_scale_uses_camera_json_else_names_file_and_image(mini, capsys):
    assert cli(argv(mini), capsys)[0] == 0
    normal = mini.out.read_bytes()
    path = scene_dir(mini) / "scene_camera.json"
    cam = json.loads(path.read_text())
    for v in cam.values():
        del v["depth_scale"]
    path.write_text(json.dumps(cam))
    out2 = mini.tmp / "res2" / "fake_mini-test.csv"
    rc, out, err = cli(argv(mini, out2), capsys)
    assert rc == 0 and poses(out2.read_bytes()) == poses(
        normal
    )  # camera.json's depth_scale 1.0 (BOP's documented place)
    camera = json.loads((mini.root / "camera.json").read_text())
    del camera["depth_scale"]
    (mini.root / "camera.json").write_text(json.dumps(camera))
    out3 = mini.tmp / "res3" / "fake_mini-test.csv"
    rc, out, err = cli(argv(mini, out3), capsys)
    assert rc == 1 and "nothing was estimated" in err
    md = skips_md(out3)
    assert "image 0: no 'depth_scale'" in md and "scene_camera.json" in md and "camera.json" in md


def test_depth_scale_default_from_camera_json_scales_depth(mini):
    from bop_toolkit_adapter.formats.dataset import BopDataset

    path = scene_dir(mini) / "scene_camera.json"
    cam = json.loads(path.read_text())
    del cam["0"]["depth_scale"]
    path.write_text(json.dumps(cam))
    camera = json.loads((mini.root / "camera.json").read_text())
    raw = BopDataset("mini", mini.bop).scene(1).depth_mm(0)
    camera["depth_scale"] = 0.1
    (mini.root / "camera.json").write_text(json.dumps(camera))
    ds = BopDataset("mini", mini.bop)
    np.testing.assert_allclose(ds.scene(1).depth_mm(0), raw * np.float32(0.1), rtol=1e-6)
    np.testing.assert_allclose(ds.scene(1).depth_mm(1)[raw > 0].max() > 100, True)  # its own 1.0 kept


def test_the_image_is_read_as_a_query_frame(mini):
    """run.process reads each image as the core's typed QueryFrame: the scene's arrays themselves."""
    from bop_oneviewall.observation import QueryFrame
    from bop_toolkit_adapter.formats.dataset import BopDataset
    from bop_toolkit_adapter.run import process

    ds = BopDataset("mini", mini.bop)
    frame, inputs, skip = process._load_image(ds, 1, 0)
    scene = ds.scene(1)
    assert isinstance(frame, QueryFrame) and skip is None and inputs
    assert np.array_equal(frame.rgb, scene.rgb(0)) and frame.rgb.dtype == np.uint8
    assert np.array_equal(frame.depth_mm, scene.depth_mm(0)) and np.array_equal(frame.K, scene.K(0))
    assert frame.hw == scene.depth_mm(0).shape


# --------------------------------------------------------------------------------------------
# 4. exit codes and the summary
# --------------------------------------------------------------------------------------------


def test_invalid_csv_exits_1_and_summary_line(mini, capsys):
    mini.use(FakeEstimator(R=np.diag([1.0, 1.0, 1.5])))  # not a rotation: the checker must refuse it
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 1 and "fails the BOP19 check" in err and "R is not orthonormal" in err
    mini.use(FakeEstimator())
    out2 = mini.tmp / "ok" / "fake_mini-test.csv"
    rc, out, err = cli(argv(mini, out2), capsys)
    assert rc == 0
    line = [x for x in out.splitlines() if x.startswith("run: ")]
    assert len(line) == 1 and f"{len(csv_rows(out2))} estimates on 8 images in " in line[0]
    assert " s; skipped: " in line[0] and str(out2) in line[0]


# --------------------------------------------------------------------------------------------
# 5. output path and cache
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "case",
    ["directory", "under_file", "bad_name", "read_only", "other_dataset", "trailing_slash", "bad_threads", "bad_split"],
)
def test_unusable_out_is_refused_before_any_work(mini, capsys, case, monkeypatch):
    made, extra = [], []
    monkeypatch.setattr(runcli, "make_estimator", lambda config: made.append(1) or FakeEstimator())
    if case == "directory":
        out, expect = mini.tmp / "x" / "fake_mini-test.csv", "existing directory"
        out.mkdir(parents=True)
    elif case == "under_file":
        (mini.tmp / "afile").write_text("x")
        out, expect = mini.tmp / "afile" / "sub" / "fake_mini-test.csv", "is a file"
    elif case == "bad_name":
        out, expect = mini.tmp / "results.csv", "METHOD_DATASET-SPLIT"
    elif case == "other_dataset":
        out, expect = mini.tmp / "fake_lmo-test.csv", "names dataset 'lmo' but the run is on 'mini'"
    elif case == "trailing_slash":
        out, expect = str(mini.tmp / "res") + "/", "not a folder"
    elif case == "bad_threads":
        out, expect, extra = mini.out, "--threads must be a positive number", ["--threads", "0"]
    elif case == "bad_split":
        out, expect, extra = mini.out, "split 'val' not found", ["--split", "val"]
    else:
        (mini.tmp / "ro").mkdir()
        os.chmod(mini.tmp / "ro", 0o555)
        out, expect = mini.tmp / "ro" / "fake_mini-test.csv", "not writable"
        if os.geteuid() == 0:  # root writes through permissions: make the file system refuse, as a ro mount
            import errno

            from bop_toolkit_adapter.integrity import outpath

            def refuse(*a, **k):
                raise OSError(errno.EROFS, "Read-only file system")

            monkeypatch.setattr(outpath.tempfile, "mkstemp", refuse)
    rc, _, err = cli(argv(mini, out, *extra), capsys)
    assert rc == 2 and expect in err and "Traceback" not in err
    assert not made  # refused before the method was even built
    assert not cache_path(mini.out).exists()


def _done_run(mini, capsys):
    assert cli(argv(mini), capsys)[0] == 0
    return mini.out.read_bytes(), cache_path(mini.out).read_text()


def test_cache_last_line_without_newline_counts_and_is_kept(mini, capsys):
    full, text = _done_run(mini, capsys)
    cache_path(mini.out).write_text(text.rstrip("\n"))  # complete last record, newline lost
    est = FakeEstimator()
    mini.use(est)
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0 and est.calls == 0  # counted done ...
    assert cache_path(mini.out).read_text() == text  # ... and kept (newline restored, not cut)
    assert mini.out.read_bytes() == full


def test_cache_cut_last_line_is_redone(mini, capsys):
    full, text = _done_run(mini, capsys)
    lines = text.splitlines()
    cache_path(mini.out).write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])
    est = FakeEstimator()
    mini.use(est)
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0 and 0 < est.calls <= 4  # the last image only
    assert poses(mini.out.read_bytes()) == poses(full) and cache_path(mini.out).read_text().count("\n") == 9


def test_corrupt_middle_cache_line_is_skipped_and_recomputed(mini, capsys):
    full, text = _done_run(mini, capsys)
    lines = text.splitlines()
    lines[3] = lines[3][:40] + "#garbage#" + lines[3][60:]  # image 2's record
    cache_path(mini.out).write_text("\n".join(lines) + "\n")
    est = FakeEstimator()
    mini.use(est)
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 0 and f"{cache_path(mini.out)}:4: corrupt cache line skipped" in out
    assert "image 1/2 will be recomputed" in out
    assert 0 < est.calls <= 4 and poses(mini.out.read_bytes()) == poses(full)
    assert "#garbage#" not in cache_path(mini.out).read_text()  # repaired
    assert len(cache_path(mini.out).read_text().splitlines()) == 9


def test_unreadable_cache_header_is_refused_and_kept(mini, capsys):
    full, text = _done_run(mini, capsys)
    broken = "{not json\n" + text.split("\n", 1)[1]
    cache_path(mini.out).write_text(broken)
    rc, out, err = cli(argv(mini), capsys)
    assert rc == 2 and "header line is not a JSON object" in err and "--no-resume" in err
    assert cache_path(mini.out).read_text() == broken and mini.out.read_bytes() == full


def test_fingerprint_diff_names_nested_fields_and_lock_is_not_reentrant(tmp_path):
    from bop_toolkit_adapter.integrity.fingerprint import diff_fingerprints
    from bop_toolkit_adapter.integrity.runlock import RunLock

    old = {"mode": "a", "config": {"coarse_steps": 5, "keep_min": 6}, "inputs": {"detections": {"sha256": "x"}}}
    new = {
        "mode": "a",
        "config": {"coarse_steps": 4, "keep_min": 6},
        "inputs": {"detections": {"sha256": "y"}},
        "seed": 1,
    }
    assert diff_fingerprints(old, new) == [
        "config.coarse_steps: 5 -> 4",
        "inputs.detections.sha256: 'x' -> 'y'",
        "seed: (absent) -> 1",
    ]
    out = tmp_path / "m_d-test.csv"
    with RunLock(out) as outer:
        with pytest.raises(BopInputError, match=f"another run is writing these outputs: pid {os.getpid()}"):
            RunLock(out).acquire()  # not re-entrant: the driver is the one place that locks
        assert lock_path(out).exists() and outer.fd is not None  # the refused second lock keeps it
        holder = json.loads(lock_path(out).read_text())
        assert holder["pid"] == os.getpid() and holder["host"]
    assert not lock_path(out).exists()
