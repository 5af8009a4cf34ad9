"""``bop-oneviewall eval-all``: a BOP_PATH of several mini datasets (two scored ones of different
seeds, one whose test GT is hidden, one with a broken targets file, one without detections), run
with a deterministic fake estimator on 2 images each: the table's rows and values (equal to ``make
eval`` on each dataset alone), the submission folder (our check, and the official toolkit's when
it is built), resume without recomputing, an interrupted dataset that costs only itself."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bop_toolkit_adapter import engine as engine_mod
from bop_toolkit_adapter.eval import all_datasets as eval_all
from bop_toolkit_adapter.eval import driver as eval_driver
from bop_toolkit_adapter.run import cli as runcli
from bop_toolkit_adapter.cli import main as cli_main
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.integrity.runlock import RunLock
from bop_toolkit_adapter.formats.submission import read_csv

pytestmark = pytest.mark.slow  # runs make eval-all end to end on generated mini datasets

N_IMAGES = 2
TOOLKIT = Path(os.environ.get("BOP_TOOLKIT_DIR", "/work/toolkit"))
COMMON = ["--mode", "lightweight", "--max-images", str(N_IMAGES), "--detections-per-object", "1", "--quiet"]


def _rot_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


class GtFake:
    """Looks the image up by its pixels and answers the GT pose of the instance whose visible mask
    overlaps the detection most, perturbed by (gt_id + 1) x 6 deg about the camera x axis and
    gt_id x 4 mm along x (so that the scores are neither 0 nor 1). ``interrupt``: (rgb digest, im_id)
    on which to raise KeyboardInterrupt once."""

    def __init__(self, lookup: dict):
        self.lookup = lookup
        self.calls: list[tuple[str, int]] = []
        self.interrupt = None

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        key = hashlib.sha256(np.ascontiguousarray(rgb).tobytes()).hexdigest()
        seed, im_id, gts = self.lookup[key]
        if self.interrupt == (seed, im_id):
            self.interrupt = None
            raise KeyboardInterrupt
        self.calls.append((seed, im_id))
        iou = [(m & mask).sum() / max((m | mask).sum(), 1) for _, _, _, m in gts]
        gt_id, R, t, _ = gts[int(np.argmax(iou))]
        R = _rot_x(6.0 * (gt_id + 1)) @ R
        t = t + np.array([4.0 * gt_id, 0.0, 0.0])
        return types.SimpleNamespace(R=R, t=t, score=1.0, n_hypotheses=1, timings={})


def _image_lookup(root: Path, seed: str) -> dict:
    ds = BopDataset(root.name, root.parent)
    out = {}
    for s in ds.scene_ids:
        sc = ds.scene(s)
        for im in sc.im_ids:
            gts = [(g.gt_id, g.R, g.t, sc.mask_visib(im, g.gt_id)) for g in sc.gt.get(im, [])]
            out[hashlib.sha256(np.ascontiguousarray(sc.rgb(im)).tobytes()).hexdigest()] = (seed, im, gts)
    return out


@pytest.fixture(scope="module")
def env(mini_split, tmp_path_factory):
    """BOP_PATH with mini1 (seed 0), mini2 (broken targets file), mini3 (seed 1), mini4 (mini3 with
    its test GT removed), mini5 (no detections); the fake estimator in this process; the scores of
    ``make eval`` on mini1 and mini3 alone."""
    from bop_toolkit_adapter.sim.mini import make_mini
    from bop_toolkit_adapter.references.provider import ReferenceProvider

    tmp = tmp_path_factory.mktemp("evalall")
    seed1 = make_mini(tmp / "gen1", seed=1, n_test=3, n_train=4)
    bop = tmp / "bop"
    (bop / "detections").mkdir(parents=True)
    for name, src, det in [
        ("mini1", mini_split, True),
        ("mini2", seed1, True),
        ("mini3", seed1, True),
        ("mini4", seed1, True),
        ("mini5", seed1, False),
    ]:
        shutil.copytree(src.root, bop / name)
        if det:
            shutil.copy(src.detections, bop / "detections" / f"cnos-fastsam_{name}-test.json")
    targets = json.loads((bop / "mini2" / "test_targets_bop19.json").read_text())
    targets[1]["inst_count"] = 0
    (bop / "mini2" / "test_targets_bop19.json").write_text(json.dumps(targets))
    for f in ("scene_gt.json", "scene_gt_info.json"):
        (bop / "mini4" / "test" / "000001" / f).unlink()
    lookup = {**_image_lookup(mini_split.root, "seed0"), **_image_lookup(seed1.root, "seed1")}
    fake = GtFake(lookup)
    mp = pytest.MonkeyPatch()
    mp.setattr(runcli, "make_estimator", lambda config: fake)  # where run_from_args reads it
    mp.setattr(engine_mod, "available_cores", lambda: 1)  # the fake lives in this process: no workers
    mp.setattr(ReferenceProvider, "get", lambda self, obj_id, **kw: self.get_frame(obj_id))
    ns = types.SimpleNamespace(bop=bop, tmp=tmp, fake=fake, alone={})
    try:
        for name in ("mini1", "mini3"):  # make eval on each dataset alone
            out = tmp / "alone" / name
            argv = ["--dataset", name, "--bop-path", str(bop), "--references", "auto", "--out", str(out)]
            argv += ["--detections", str(bop / "detections" / f"cnos-fastsam_{name}-test.json"), "--overlays", "0"]
            assert eval_driver.main(argv + COMMON) == 0
            ns.alone[name] = json.loads((out / "scores_bop19.json").read_text())
        yield ns
    finally:
        mp.undo()


def _eval_all(env, out, *extra):
    return cli_main(["eval-all", "--bop-path", str(env.bop), "--out", str(out), *COMMON, *extra])


def _rows(out) -> dict:
    return {r["dataset"]: r for r in json.loads((out / "eval_all.json").read_text())["rows"]}


def _no_time(path) -> list[str]:
    return [ln.rsplit(",", 1)[0] for ln in Path(path).read_text().splitlines()]


@pytest.fixture(scope="module")
def first_run(env):
    """eval-all over the whole BOP_PATH, once: its folder, exit status, stderr and the fake's calls."""
    out = env.tmp / "all"
    n0 = len(env.fake.calls)
    rc = _eval_all(env, out)
    return types.SimpleNamespace(out=out, rc=rc, calls=env.fake.calls[n0:])


def test_eval_all_table_submission_and_resume(env, first_run, capsys):
    out = first_run.out
    assert first_run.rc == 1  # mini2 failed, mini5 skipped: the exit status says so
    calls_first = first_run.calls
    rows = _rows(out)
    assert list(rows) == ["mini1", "mini2", "mini3", "mini4", "mini5"]
    assert {n: r["status"] for n, r in rows.items()} == {
        "mini1": "scored",
        "mini2": "failed",
        "mini3": "scored",
        "mini4": "GT not public",
        "mini5": "skipped",
    }
    assert "test_targets_bop19.json" in rows["mini2"]["note"] and "inst_count" in rows["mini2"]["note"]
    assert "cnos-fastsam_mini5-test" in rows["mini5"]["note"] and "bop-challenge-2023" in rows["mini5"]["note"]
    # the scored rows equal make eval on each dataset alone (same CSV rows; the time is per run)
    for name in ("mini1", "mini3"):
        r, alone = rows[name], env.alone[name]
        for col, key in eval_all.SCORE_KEYS.items():
            assert r[col] == alone[key], (name, col)
        assert 0.0 < r["ar"] < 1.0 and 0.0 < r["add_s_01d"] <= 1.0
        csv = out / name / f"oneviewall_{name}-test.csv"
        assert _no_time(csv) == _no_time(env.tmp / "alone" / name / csv.name)
        ests = read_csv(csv)
        assert r["n_estimates"] == len(ests) == alone["n_estimates"]
        assert r["n_images"] == N_IMAGES == len({(e.scene_id, e.im_id) for e in ests})
        assert r["n_targets"] == alone["n_targets"]
        per_image = {}
        for e in ests:
            per_image.setdefault((e.scene_id, e.im_id), e.time)
        assert r["time_per_image_s"] == pytest.approx(np.mean(list(per_image.values())))
    assert rows["mini1"]["ar"] != rows["mini3"]["ar"]  # two datasets, two different results
    # GT hidden: run and checked, not scored; its CSV is mini3's (the same images and detections)
    r4 = rows["mini4"]
    assert r4["ar"] is None and r4["add_s_01d"] is None and "no scene_gt.json in test scene(s) 1" in r4["note"]
    assert r4["n_estimates"] == rows["mini3"]["n_estimates"] and r4["n_targets"] == rows["mini3"]["n_targets"]
    assert (
        _no_time(out / "mini4" / "oneviewall_mini4-test.csv")[1:]
        == _no_time(out / "mini3" / "oneviewall_mini3-test.csv")[1:]
    )
    assert not (out / "mini4" / "scores_bop19.json").exists()
    assert "not scored" in (out / "mini4" / "eval.md").read_text()
    # the Markdown and CSV tables hold the same rows
    md = (out / "eval_all.md").read_text()
    assert f"| mini1 | scored | {rows['mini1']['ar']:.4f} | {rows['mini1']['ar_vsd']:.4f} |" in md
    assert "| mini4 | GT not public | - |" in md and "BOP19 average AR: not available" in md
    assert "missing: lmo (not in this run)" in md
    table = (out / "eval_all.csv").read_text().splitlines()
    assert table[0].startswith("dataset,status,ar,ar_vsd,ar_mssd,ar_mspd,add_s_01d,time_per_image_s,n_images")
    assert [ln.split(",")[0] for ln in table[1:]] == list(rows)
    # the submission folder: the three finished datasets, each passing check, named for the leaderboard
    sub = out / "submission"
    assert sorted(p.name for p in sub.glob("*.csv")) == [f"oneviewall_mini{i}-test.csv" for i in (1, 3, 4)]
    for i in (1, 3, 4):
        csv = sub / f"oneviewall_mini{i}-test.csv"
        assert csv.read_bytes() == (out / f"mini{i}" / csv.name).read_bytes()
        assert cli_main(["check", str(csv), "--dataset", f"mini{i}", "--bop-path", str(env.bop)]) == 0
    assert not (sub / eval_all.CORE_ZIP).exists() and "incomplete" in (sub / "SUBMIT.md").read_text()
    # each scored dataset ran its 2 images once, the GT-hidden one too
    assert len(calls_first) == sum(rows[n]["n_estimates"] for n in ("mini1", "mini3", "mini4"))

    # the same command again: nothing recomputed, the same table
    capsys.readouterr()
    n1 = len(env.fake.calls)
    assert _eval_all(env, out) == 1
    assert len(env.fake.calls) == n1
    rows2 = _rows(out)
    for name in ("mini1", "mini3", "mini4"):
        assert rows2[name]["reused"] is True
        assert {k: v for k, v in rows2[name].items() if k != "reused"} == {
            k: v for k, v in rows[name].items() if k != "reused"
        }
    cap = capsys.readouterr()
    assert "not redone" in cap.out and "mini2: failed" in cap.err and "mini5: skipped" in cap.err
    # a changed setting makes a finished dataset stale: its run refuses to resume, as `run` does,
    # and says how to start fresh; --no-resume redoes it (the others stay as they were)
    assert _eval_all(env, out, "--datasets", "mini1", "--seed", "1") == 1
    r = _rows(out)["mini1"]
    assert r["status"] == "failed" and "seed" in r["note"] and "--no-resume" in r["note"]
    assert not (out / "submission" / "oneviewall_mini1-test.csv").exists()
    n2 = len(env.fake.calls)
    assert _eval_all(env, out, "--datasets", "mini1", "--seed", "1", "--no-resume") == 0
    # the table and the submission folder still cover the datasets finished by the earlier invocation
    assert [(n, r["status"]) for n, r in _rows(out).items()] == [
        ("mini1", "scored"),
        ("mini3", "scored"),
        ("mini4", "GT not public"),
    ]
    assert len(list((out / "submission").glob("*.csv"))) == 3
    assert (out / "submission" / "SUBMIT.md").read_text().count("| oneviewall_mini") == 3
    assert len(env.fake.calls) - n2 == rows["mini1"]["n_estimates"]
    r = _rows(out)["mini1"]
    assert r["status"] == "scored" and not r["reused"] and r["ar"] == rows["mini1"]["ar"]
    assert (out / "submission" / "oneviewall_mini1-test.csv").is_file()
    capsys.readouterr()


def test_interrupted_dataset_costs_only_itself(env, capsys):
    out = env.tmp / "interrupted"
    env.fake.interrupt = ("seed1", 1)  # mini3's second image
    n0 = len(env.fake.calls)
    assert _eval_all(env, out, "--datasets", "mini1,mini3") == 130
    rows = _rows(out)
    assert rows["mini1"]["status"] == "scored" and rows["mini3"]["status"] == "interrupted"
    assert [p.name for p in (out / "submission").glob("*.csv")] == ["oneviewall_mini1-test.csv"]
    first = env.fake.calls[n0:]
    assert ("seed1", 0) in first and ("seed1", 1) not in first
    # resume: mini1 is not redone, mini3 does its second image only
    n1 = len(env.fake.calls)
    assert _eval_all(env, out, "--datasets", "mini1,mini3") == 0
    assert set(env.fake.calls[n1:]) == {("seed1", 1)}
    rows = _rows(out)
    assert rows["mini1"]["reused"] and rows["mini3"]["status"] == "scored" and not rows["mini3"]["reused"]
    for col, key in eval_all.SCORE_KEYS.items():
        assert rows["mini3"][col] == env.alone["mini3"][key]
    # a dataset folder another eval is writing (its eval.lock held): that dataset fails, naming the
    # holder, and the next one is still done (--redo: mini3 again, from its cache: no estimation)
    capsys.readouterr()
    n2 = len(env.fake.calls)
    with RunLock(out / "mini1" / "eval", lock_file=out / "mini1" / "eval.lock", command="make eval (test)"):
        assert _eval_all(env, out, "--datasets", "mini1,mini3", "--redo") == 1
    assert len(env.fake.calls) == n2
    rows = _rows(out)
    assert rows["mini1"]["status"] == "failed" and "another eval is writing" in rows["mini1"]["note"]
    assert "make eval (test)" in rows["mini1"]["note"]
    assert rows["mini3"]["status"] == "scored" and not rows["mini3"]["reused"]
    assert rows["mini3"]["ar"] == env.alone["mini3"]["bop19_average_recall"]
    assert [p.name for p in (out / "submission").glob("*.csv")] == ["oneviewall_mini3-test.csv"]
    assert "mini1: failed" in capsys.readouterr().err


def test_bop19_average_and_core_zip(tmp_path):
    """The BOP19 line: the average of the seven core ARs once all are scored, else which are missing
    and why; the zip of the seven core CSVs once all seven are in the submission folder."""
    R = eval_all.Row
    ars = dict(zip(eval_all.CORE_DATASETS, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]))
    rows = [R(n, "scored", ar=a) for n, a in ars.items()]
    s = eval_all.bop19_summary(rows)
    assert s["complete"] and s["average_ar"] == pytest.approx(0.4)
    rows[4] = R("itodd", "GT not public")
    rows[5] = R("hb", "failed", note="x")
    s = eval_all.bop19_summary(rows)
    assert not s["complete"] and s["average_ar"] is None
    assert s["missing"] == {"itodd": "GT not public: the BOP server scores it", "hb": "failed"}
    assert s["mean_ar_scored_core"] == pytest.approx(np.mean([0.1, 0.2, 0.3, 0.4, 0.7]))
    # submission: seven finished core datasets -> the zip; one unfinished -> no zip, its stale CSV removed
    for n in eval_all.CORE_DATASETS:
        (tmp_path / n).mkdir()
        (tmp_path / n / f"m_{n}-test.csv").write_text(f"{n}\n")
    fin = [R(n, "scored" if n != "hb" else "GT not public") for n in eval_all.CORE_DATASETS]
    info = eval_all.write_submission(fin, tmp_path, "m", "test")
    with zipfile.ZipFile(tmp_path / "submission" / eval_all.CORE_ZIP) as z:
        assert sorted(z.namelist()) == sorted(f"m_{n}-test.csv" for n in eval_all.CORE_DATASETS)
        assert z.read("m_hb-test.csv") == b"hb\n"
    assert info["core_zip"] == eval_all.CORE_ZIP and not info["core_missing"]
    fin[0] = R("lmo", "failed")
    info = eval_all.write_submission(fin, tmp_path, "m", "test")
    assert info["core_missing"] == ["lmo"] and not (tmp_path / "submission" / eval_all.CORE_ZIP).exists()
    assert not (tmp_path / "submission" / "m_lmo-test.csv").exists()


def test_detections_and_references_rules(tmp_path):
    d = tmp_path / "detections"
    d.mkdir()
    for n in ("cnos-fastsam_lmo-test_8ca61cb0.json", "cnos-fastsam_lm-test_x.json", "sim-cnos_tless-test.json"):
        (d / n).write_text("[]")
    pats = [eval_all.DEFAULT_DETECTIONS_PATTERN]
    assert eval_all.find_detections("lmo", "test", d, pats)[0].name == "cnos-fastsam_lmo-test_8ca61cb0.json"
    assert eval_all.find_detections("lm", "test", d, pats)[0].name == "cnos-fastsam_lm-test_x.json"
    assert eval_all.find_detections("tless", "test", d, pats) == (None, 0)
    assert eval_all.find_detections("tless", "test", d, [*pats, "sim-cnos_{dataset}-{split}.json"])[0] is not None
    refs = tmp_path / "linemod_real"
    refs.mkdir()
    (tmp_path / "h3" / "onboarding_static").mkdir(parents=True)
    assert eval_all.choose_references("lmo", tmp_path / "lmo", "auto", str(refs)) == str(refs)
    assert eval_all.choose_references("lmo", tmp_path / "lmo", "auto", str(tmp_path / "absent")) == "auto"
    assert eval_all.choose_references("ycbv", tmp_path / "ycbv", "auto", str(refs)) == "auto"
    assert eval_all.choose_references("hopev2", tmp_path / "h3", "auto", None) == "onboarding"
    assert eval_all.choose_references("lmo", tmp_path / "lmo", "rendered", str(refs)) == "rendered"
    assert eval_all.parse_datasets("bop19,lmo,mini", tmp_path) == [*eval_all.CORE_DATASETS, "mini"]


def test_official_toolkit_accepts_the_submission(env, first_run):
    """The submission CSVs pass the official toolkit's check_results_bop19.py (when it is built)."""
    if not (TOOLKIT / "env.sh").is_file():
        pytest.skip(f"needs the official BOP toolkit built at {TOOLKIT} (../shared/tools/bop_toolkit/README.md)")
    sub = first_run.out / "submission"
    names = sorted(p.name for p in sub.glob("*.csv"))
    script = (
        f'source "{TOOLKIT}/env.sh" && export BOP_RESULTS_PATH="{sub}" && cd "$TK/bop_toolkit" && '
        f"python scripts/check_results_bop19.py --result_filenames={','.join(names)}"
    )
    env_vars = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env_vars.update(BOP_DIR=str(env.bop), OUT=str(env.tmp / "tk"))
    res = subprocess.run(["bash", "-c", script], capture_output=True, text=True, env=env_vars, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (res.stdout + res.stderr).count("Check msg: OK") == len(names) == 3


def test_bad_input_and_locked_out_one_line(env, tmp_path, capsys):
    """Bad input and a locked --out: exit 2 and one line on stderr naming what is wrong, before any
    dataset is run."""
    n0 = len(env.fake.calls)
    empty = tmp_path / "empty"
    empty.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    locked = tmp_path / "locked"
    locked.mkdir()
    base = ["eval-all", *COMMON]
    cases = [
        (["--bop-path", str(tmp_path / "absent"), "--out", str(tmp_path / "o")], "dataset root is not a folder"),
        (["--bop-path", str(empty), "--out", str(tmp_path / "o")], "no dataset found"),
        (["--bop-path", str(env.bop), "--out", str(a_file)], "--out must be a folder"),
        (["--bop-path", str(env.bop), "--out", str(tmp_path / "o"), "--task", "detection"], "target task"),
        (["--bop-path", str(env.bop), "--out", str(tmp_path / "o"), "--detections", "x.json"], "--detections-dir"),
        (["--bop-path", str(env.bop), "--out", str(tmp_path / "o"), "--threads", "0"], "--threads"),
    ]
    for argv, expected in cases:
        capsys.readouterr()
        assert cli_main(base + argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and expected in err and "\n" not in err, (argv, err)
    with RunLock(locked / "eval_all", lock_file=locked / eval_all.LOCK_NAME, command="eval-all (test)"):
        capsys.readouterr()
        assert cli_main(base + ["--bop-path", str(env.bop), "--out", str(locked)]) == 2
        err = capsys.readouterr().err.strip()
        assert "another eval-all is writing these outputs" in err and "eval-all (test)" in err and "\n" not in err
    assert not (locked / "eval_all.md").exists()
    assert len(env.fake.calls) == n0


def test_width_options_reach_every_run_and_keep_results(tmp_path):
    """--workers / --engine / Ray / --threads are passed to each dataset's run, and do not make a
    finished dataset stale; a setting that decides the result does."""
    import argparse

    p = argparse.ArgumentParser(conflict_handler="resolve")
    p.set_defaults(_argv=None)
    eval_all.add_arguments(p)
    ds = types.SimpleNamespace(root=tmp_path)

    def ns_of(*argv):
        args = p.parse_args(["--out", str(tmp_path / "o"), *argv])
        return eval_all.dataset_args(args, "lmo", tmp_path, "gt", "rendered", tmp_path / "o" / "lmo")

    wide = ns_of("--workers", "3", "--engine", "ray", "--address", "head:6379", "--num-workers", "4", "--threads", "2")
    assert (wide.workers, wide.engine, wide.address, wide.num_workers, wide.threads) == (3, "ray", "head:6379", 4, 2)
    assert (wide.dataset, wide.detections, wide.references) == ("lmo", "gt", "rendered")
    assert wide.out == str(tmp_path / "o" / "lmo") and wide.max_images is None
    narrow = eval_all.dataset_settings(ns_of("--workers", "1"), ds, True)
    assert eval_all.dataset_settings(wide, ds, True) == narrow
    assert eval_all.dataset_settings(ns_of("--seed", "1"), ds, True) != narrow
    assert eval_all.dataset_settings(ns_of("--max-images", "2"), ds, True) != narrow


def test_gt_missing_catalog_and_files(env, tmp_path):
    """Not scored: a dataset whose parameters say its test GT is not public (the catalog's ITODD and
    HB; here a mini dataset's dataset_params.json), or one whose test scenes lack scene_gt.json."""
    shutil.copytree(env.bop / "mini3", tmp_path / "hid")
    params = json.loads((tmp_path / "hid" / "dataset_params.json").read_text())
    (tmp_path / "hid" / "dataset_params.json").write_text(json.dumps({**params, "test_gt_public": False}))
    assert "test GT not public" in eval_all.gt_missing(BopDataset("hid", tmp_path))
    assert "scene_gt.json" in eval_all.gt_missing(BopDataset("mini4", env.bop))
    assert eval_all.gt_missing(BopDataset("mini3", env.bop)) is None
    from bop_toolkit_adapter.formats.dataset_catalog import DATASET_PARAMS

    assert not DATASET_PARAMS["itodd"].test_gt_public and not DATASET_PARAMS["hb"].test_gt_public
    assert all(DATASET_PARAMS[n].test_gt_public for n in eval_all.CORE_DATASETS if n not in ("itodd", "hb"))


def test_make_eval_all_passes_the_options_on():
    """`make eval-all`'s command line parses with eval-all's parser into the options given."""
    import argparse
    import shlex

    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    repo = Path(__file__).resolve().parents[2]
    make_vars = ["BOP_PATH=x", "DATASETS=lmo,mini", "WORKERS=2", "ENGINE=ray", "ADDRESS=10.0.0.1:6379"]
    make_vars += ["THREADS=1", "MAX_IMAGES=3", "OUT_ALL=o", "MODE=lightweight", "DETECTIONS=gt"]

    def dry_run(*extra):
        r = subprocess.run(
            ["make", "--no-print-directory", "-n", "eval-all", *make_vars, *extra],
            cwd=repo,
            capture_output=True,
            text=True,
            env={k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "REFERENCES")},
        )
        assert r.returncode == 0, r.stderr
        words = shlex.split(r.stdout.replace("\\\n", " "))
        assert words[0].endswith("bop-oneviewall") and words[1] == "eval-all"
        p = argparse.ArgumentParser(conflict_handler="resolve")
        p.set_defaults(_argv=None)
        return eval_all.add_arguments(p).parse_args(words[2:])

    a = dry_run()
    assert (a.bop_path, a.datasets, a.out, a.mode, a.max_images, a.detections) == (
        "x",
        "lmo,mini",
        "o",
        "lightweight",
        3,
        "gt",
    )
    assert (a.workers, a.engine, a.address, a.threads, a.references) == (2, "ray", "10.0.0.1:6379", 1, "auto")
    assert a.detections_pattern.split(",")[0] == eval_all.DEFAULT_DETECTIONS_PATTERN
    assert dry_run("REFERENCES=rendered").references == "rendered"
