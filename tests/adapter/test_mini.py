import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import mini_fingerprint

from bop_toolkit_adapter.sim import mini
from bop_toolkit_adapter.sim.detection_sim import dataset_gt_masks, measure
from bop_toolkit_adapter.sim.mini import generate as mini_generate
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.formats.detections import detections_by_image, load_detections, top_k_per_object
from bop_toolkit_adapter.errors import BopInputError

pytestmark = pytest.mark.slow  # the whole module: it generates its own mini-splits (through the CLI, other seeds)


def _hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """The mini split generated once through the CLI (seed 0)."""
    from bop_toolkit_adapter.cli import main

    out = tmp_path_factory.mktemp("mini_cli")
    assert main(["make-mini", "--out", str(out), "--seed", "0"]) == 0
    return out


@pytest.fixture(scope="module")
def ds(generated):
    return BopDataset("mini", generated)


def _surface_tree(model, n=150_000, seed=0):
    """KD-tree over dense surface samples of a model (mm); returns (tree, spacing_mm)."""
    import trimesh
    from scipy.spatial import cKDTree

    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    spacing = float(np.sqrt(mesh.area / n))
    return cKDTree(pts), spacing


def test_deterministic_and_seed_dependent(generated, tmp_path):
    again = mini.make_mini(tmp_path / "a", seed=0)
    assert again.root == tmp_path / "a" / "mini"
    h0 = _hashes(generated)
    assert h0 == _hashes(tmp_path / "a")  # byte-identical, CLI and function alike
    assert "detections/sim-cnos_mini-test.json" in h0 and "mini/test/000001/depth/000000.png" in h0
    other = mini.make_mini(tmp_path / "b", seed=1, n_test=2, n_train=1)
    h1 = _hashes(tmp_path / "b")
    assert h1["mini/test/000001/scene_gt.json"] != h0["mini/test/000001/scene_gt.json"]
    assert h1["mini/models/obj_000001.ply"] == h0["mini/models/obj_000001.ply"]  # objects do not depend on the seed
    assert other.n_test_images == 2
    # nothing temporary is left behind
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["detections", "mini"]


GOLDEN = Path(__file__).resolve().parents[1] / "data" / "mini_seed0_fingerprint.json"


def _versions() -> dict[str, str]:
    import cv2
    import scipy
    import torch
    import trimesh

    return {
        "numpy": np.__version__,
        "torch": torch.__version__.split("+")[0],
        "opencv": cv2.__version__,
        "trimesh": trimesh.__version__,
        "scipy": scipy.__version__,
    }


@pytest.mark.float_sensitive
def test_same_output_as_recorded_on_any_cpu(generated):
    """The seed-0 output is the recorded one: every file byte for byte or, where the CPU's vector
    path moves the last bits of its floats, within the tolerances of tests/mini_fingerprint.py
    (a regression guard that holds on every CPU; identity is promised on one machine only). With
    other library versions only the model files are compared (and the test says so)."""
    golden = json.loads(GOLDEN.read_text())
    got = mini_fingerprint.fingerprints(generated)
    assert sorted(got) == sorted(golden["files"])  # the same files
    names = sorted(got)
    if _versions() != golden["versions"]:
        names = [k for k in names if k.startswith("mini/models")]
    bad = {k: d for k in names if (d := mini_fingerprint.differences(got[k], golden["files"][k]))}
    first = dict(list(bad.items())[:3])
    assert not bad, f"{len(bad)} files differ from the recorded output beyond CPU rounding: {first}"
    if len(names) < len(got):
        pytest.skip(
            f"rendered files recorded with {golden['versions']}, this machine has {_versions()}: "
            "only the model files were compared"
        )


def test_fingerprint_tolerates_rounding_not_changes(generated, tmp_path):
    """The comparison above can fail: one coordinate moved by 0.1 mm is a difference, a last-bit change
    of every float is not."""
    src = generated / "mini" / "models" / "obj_000001.ply"
    want = mini_fingerprint.fingerprint(src)
    data = bytearray(src.read_bytes())
    start = data.index(b"end_header\n") + len(b"end_header\n")
    n_v = int(data[:start].decode().split("element vertex ")[1].split()[0])
    vdt = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    v = np.frombuffer(bytes(data[start : start + n_v * vdt.itemsize]), vdt).copy()

    def with_vertices(v_new, name):
        out = tmp_path / name
        out.write_bytes(bytes(data[:start]) + v_new.tobytes() + bytes(data[start + n_v * vdt.itemsize :]))
        return mini_fingerprint.fingerprint(out)

    ulp = v.copy()
    ulp["p"] = np.nextafter(ulp["p"], np.float32(np.inf))  # every coordinate one float32 ulp up
    assert mini_fingerprint.differences(with_vertices(ulp, "ulp.ply"), want) == []
    moved = v.copy()
    moved["p"][7, 0] += np.float32(0.1)
    assert mini_fingerprint.differences(with_vertices(moved, "moved.ply"), want)
    swapped = v.copy()
    swapped["p"][[3, 4]] = swapped["p"][[4, 3]]  # same values, other places
    assert mini_fingerprint.differences(with_vertices(swapped, "swapped.ply"), want)


def test_hard_detections_option_changes_nothing_else(generated, tmp_path):
    res = mini.make_mini(tmp_path, seed=0, hard_detections=True)
    assert res.hard_detections == tmp_path / "detections" / mini.HARD_DETECTIONS_NAME
    h = _hashes(tmp_path)
    hard_key = f"detections/{mini.HARD_DETECTIONS_NAME}"
    assert h.pop(hard_key) and h == _hashes(generated)  # the default files are untouched
    ds = BopDataset("mini", tmp_path)
    gts = dataset_gt_masks(ds)
    easy = measure(gts, load_detections(res.detections))
    hard = measure(gts, load_detections(res.hard_detections))
    assert easy["outscored"] == 0.0 and hard["outscored"] > 0.0
    assert hard["fp_per_image"] > 2 * easy["fp_per_image"]
    assert np.median(hard["ious"]) < np.median(easy["ious"]) - 0.05
    # seeded: the same seed gives the same file
    again = mini.make_mini(tmp_path / "again", seed=0, n_test=8, hard_detections=True)
    assert again.hard_detections.read_bytes() == res.hard_detections.read_bytes()


def test_loads_as_bop_dataset(ds):
    p = ds.params
    assert p.obj_ids == (1, 2, 3, 4) and p.im_size == (mini.IM_WIDTH, mini.IM_HEIGHT)
    assert p.symmetric_obj_ids == (1, 2) and p.vsd_delta_mm == 15.0
    raw = json.loads((ds.root / "dataset_params.json").read_text())
    assert raw["seed"] == 0 and raw["generator_version"] == mini.GENERATOR_VERSION
    assert ds.scene_ids == [1]
    sc = ds.scene(1)
    assert sc.im_ids == list(range(mini.N_TEST_IMAGES))
    assert np.allclose(sc.K(0), mini.MINI_K)
    assert sc.rgb(0).shape == (240, 320, 3) and sc.depth_mm(0).shape == (240, 320)
    # targets = the instances with visib_fract >= 0.1
    expected = sorted((1, im, g.obj_id) for im, gts in sc.gt.items() for g in gts if g.visib_fract >= 0.1)
    got = sorted((t.scene_id, t.im_id, t.obj_id) for t in ds.targets())
    assert got == expected and len(got) >= 28
    assert all(t.inst_count == 1 for t in ds.targets())
    # GT rotations are rotations
    for gts in sc.gt.values():
        for g in gts:
            assert np.allclose(g.R @ g.R.T, np.eye(3), atol=1e-9) and np.linalg.det(g.R) > 0
    # the train split is a readable BOP split too
    train = BopDataset("mini", ds.bop_path, split="train")
    assert train.scene(1).im_ids == list(range(mini.N_TRAIN_IMAGES))


def test_models_and_symmetries(ds):
    from scipy.spatial import cKDTree
    from scipy.spatial.distance import pdist

    info = ds.models_info
    assert sorted(info) == [1, 2, 3, 4]
    assert info[1].symmetries_continuous and np.allclose(info[1].symmetries_continuous[0]["axis"], [0, 0, 1])
    assert np.allclose(info[1].symmetries_continuous[0]["offset"], 0)
    assert len(info[2].symmetries_discrete) == 1
    S = info[2].symmetries_discrete[0]
    assert np.allclose(S, np.diag([-1.0, -1.0, 1.0, 1.0]))
    assert not info[3].is_symmetric and not info[4].is_symmetric
    for obj_id in (1, 2, 3, 4):
        m = ds.model(obj_id)
        assert m.colors is not None and m.colors.shape == m.vertices.shape
        assert 60 <= info[obj_id].diameter <= 200
        assert info[obj_id].diameter == pytest.approx(pdist(m.vertices.astype(np.float64)).max(), rel=1e-5)
        size = m.vertices.max(0) - m.vertices.min(0)
        assert np.allclose(size, info[obj_id].extent, atol=1e-3)
        assert np.allclose((m.vertices.max(0) + m.vertices.min(0)) / 2, 0, atol=1e-3)  # bbox-centred

    # the symmetries are real (shape and colour), and the asymmetric objects are not symmetric
    def sym_error(obj_id, R):
        m = ds.model(obj_id)
        v = m.vertices.astype(np.float64)
        tree = cKDTree(v)
        d, idx = tree.query(v @ R.T)
        return np.percentile(d, 95), np.abs(m.colors[idx] - m.colors).mean()

    Rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])  # noqa: E731
    g, c = sym_error(2, S[:3, :3])
    assert g < 1.0 and c < 0.02
    g, c = sym_error(2, np.diag([1.0, -1.0, -1.0]))  # the box's flip about x is not a symmetry
    assert g > 5.0
    for a in (0.3, 1.0, 2.0):  # the cone: any angle about z (vertices every 7.5 deg: compare colours)
        _, c = sym_error(1, Rz(np.deg2rad(7.5) * round(a / np.deg2rad(7.5))))
        assert c < 0.01
    for obj_id in (3, 4):
        for R in (Rz(np.pi), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0])):
            g, c = sym_error(obj_id, R)
            assert g > 5.0 or c > 0.1


def test_masks_match_gt_info(ds, generated):
    for split in ("test", "train"):
        d = ds if split == "test" else BopDataset("mini", generated, split="train")
        sc = d.scene(1)
        raw_info = json.loads((sc.dir / "scene_gt_info.json").read_text())
        for im_id in sc.im_ids:
            union = np.zeros((240, 320), int)
            depth = sc.depth_mm(im_id)
            for g in sc.gt[im_id]:
                m, mv = sc.mask(im_id, g.gt_id), sc.mask_visib(im_id, g.gt_id)
                gi = raw_info[str(im_id)][g.gt_id]
                assert not (mv & ~m).any()
                assert gi["px_count_all"] == m.sum() and gi["px_count_visib"] == mv.sum() == g.px_count_visib
                assert g.visib_fract == pytest.approx(mv.sum() / m.sum())
                assert gi["px_count_valid"] == int((m & (depth > 0)).sum())
                ys, xs = np.nonzero(mv)
                assert list(g.bbox_visib) == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
                ys, xs = np.nonzero(m)
                assert list(g.bbox_obj) == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
                # no object is cut by the image border
                assert xs.min() > 0 and ys.min() > 0 and xs.max() < 319 and ys.max() < 239
                union += mv
            assert union.max() <= 1  # visible masks are disjoint
        vf = [g.visib_fract for gts in sc.gt.values() for g in gts]
        if split == "train":
            assert min(vf) >= 0.9  # reference frames: every object well visible
        else:
            assert min(vf) < 0.9  # some mutual occlusion in the test images


@pytest.fixture(scope="module")
def surface_trees(ds):
    return {o: _surface_tree(ds.model(o)) for o in ds.params.obj_ids}


@pytest.mark.parametrize("split, im_ids", [("test", (0, 3, 6)), ("train", (1,))])
def test_depth_lies_on_the_posed_meshes_and_the_plane(ds, surface_trees, split, im_ids):
    sc = (ds if split == "test" else BopDataset("mini", ds.bop_path, split=split)).scene(1)
    K = sc.K(0)
    trees = surface_trees
    cam = json.loads((sc.dir / "scene_camera.json").read_text())
    on_obj_res, hole_frac = [], []
    for im_id in im_ids:
        depth = sc.depth_mm(im_id)
        ys, xs = np.mgrid[:240, :320]
        # back-projection with the rendering convention: pixel (x, y) is the ray through (x + 0.5, y + 0.5)
        X = np.stack([(xs + 0.5 - K[0, 2]) / K[0, 0] * depth, (ys + 0.5 - K[1, 2]) / K[1, 1] * depth, depth], -1)
        any_mask = np.zeros((240, 320), bool)
        for g in sc.gt[im_id]:
            m = sc.mask(im_id, g.gt_id)
            any_mask |= m
            sel = sc.mask_visib(im_id, g.gt_id) & (depth > 0)
            P = (X[sel] - g.t) @ g.R  # camera -> model frame
            tree, spacing = trees[g.obj_id]
            dist, _ = tree.query(P)
            z = depth[sel]
            sigma = 1.425e-6 * z**2  # mm
            assert np.median(dist) < 1.0
            assert np.mean(dist < 4 * sigma + 0.5 + 2 * spacing) > 0.99
            on_obj_res.append(dist)
        # the support plane: world z = 0
        Rw = np.array(cam[str(im_id)]["cam_R_w2c"]).reshape(3, 3)
        tw = np.array(cam[str(im_id)]["cam_t_w2c"])
        bg = ~any_mask & (depth > 0)
        near = bg & (depth < 1500)
        Pn = (X[near] - tw) @ Rw
        # back-projected plane pixels lie on world z = 0 within a few sigma (+ 0.5 mm rounding)
        zs = depth[near]
        assert np.mean(np.abs(Pn[:, 2]) < 4 * 1.425e-6 * zs**2 + 0.6) > 0.98
        assert np.abs(np.median(Pn[:, 2])) < 0.3
        # holes: ~1 % random dropout plus part of the discontinuity pixels, on the plane's pixels
        rays = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
        with np.errstate(divide="ignore"):
            z_plane = (Rw[:, 2] @ tw) / (rays @ Rw[:, 2])
        Pp = (rays * z_plane[..., None] - tw) @ Rw
        on_plane = (z_plane > 0) & (z_plane < 3500) & (np.abs(Pp[..., :2]).max(-1) < 1450) & ~any_mask
        assert on_plane.mean() > 0.5
        hole_frac.append(float((depth[on_plane] == 0).mean()))
        assert (depth[any_mask] == 0).mean() > 0.02  # edge dropout hits the objects' borders
    assert all(0.005 < f < 0.03 for f in hole_frac), hole_frac
    # the depth is noisy (not the exact render): some residual, but sub-mm in the median
    allres = np.concatenate(on_obj_res)
    assert 0.2 < np.mean(allres) < 1.2


def test_rgb_is_informative(ds):
    sc = ds.scene(1)
    rgb = sc.rgb(0).astype(float)
    means = []
    for g in sc.gt[0]:
        mv = sc.mask_visib(0, g.gt_id)
        means.append(rgb[mv].mean(0))
        assert rgb[mv].std(0).max() > 10  # a colour pattern, not a flat colour
    means = np.array(means)
    # objects differ in colour from each other
    d = np.linalg.norm(means[:, None] - means[None], axis=-1)
    assert d[np.triu_indices(len(means), 1)].min() > 5
    # camera noise: neighbouring pixels on the plane are not identical
    plane = np.ones((240, 320), bool)
    for g in sc.gt[0]:
        plane &= ~sc.mask(0, g.gt_id)
    assert np.mean(np.abs(np.diff(rgb[..., 1], axis=1))[plane[:, 1:] & plane[:, :-1]]) > 1.0


def test_simulated_detections(ds, generated):
    dets = load_detections(generated / "detections" / mini.DETECTIONS_NAME)
    sc = ds.scene(1)
    raw = json.loads((generated / "detections" / mini.DETECTIONS_NAME).read_text())
    assert all(isinstance(e["segmentation"]["counts"], list) for e in raw)  # uncompressed RLE
    by = detections_by_image(dets)
    assert sorted(by) == [(1, i) for i in sc.im_ids]
    assert all(len({d.time for d in lst}) == 1 and 0.15 <= lst[0].time <= 0.45 for lst in by.values())
    n_true, n_fp = 0, 0
    for d in dets:
        assert d.mask.shape == (240, 320)
        ious = {}
        for g in sc.gt[d.im_id]:
            mv = sc.mask_visib(d.im_id, g.gt_id)
            ious[g.obj_id] = (d.mask & mv).sum() / (d.mask | mv).sum()
        if ious.get(d.obj_id, 0) > 0.5:
            n_true += 1
        else:
            n_fp += 1
            assert d.score <= 0.45
    assert n_fp >= 2 and n_true >= 28
    # the top detection of a well visible object is that object
    top = top_k_per_object(dets, 1)
    for im_id in sc.im_ids:
        for g in sc.gt[im_id]:
            if g.visib_fract > 0.5:
                d = top[(1, im_id, g.obj_id)][0]
                mv = sc.mask_visib(im_id, g.gt_id)
                assert (d.mask & mv).sum() / (d.mask | mv).sum() > 0.5


def test_partial_output_never_looks_complete(tmp_path, monkeypatch):
    good = mini.make_mini(tmp_path, seed=0, n_test=1, n_train=1)
    before = _hashes(tmp_path)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(mini_generate, "_write_scene", boom)
    with pytest.raises(OSError, match="disk full"):
        mini.make_mini(tmp_path, seed=5, n_test=1, n_train=1)
    # the previous complete dataset is untouched, and no temporary folder is left
    assert _hashes(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["detections", "mini"]
    assert good.root.is_dir()
    fresh = tmp_path / "fresh"
    with pytest.raises(OSError):
        mini.make_mini(fresh, seed=0)
    assert not (fresh / "mini").exists()


def test_bad_arguments(tmp_path, capsys):
    from bop_toolkit_adapter.cli import main

    with pytest.raises(BopInputError, match="n_test"):
        mini.make_mini(tmp_path, n_test=0)
    (tmp_path / "file").write_text("x")
    with pytest.raises(BopInputError, match="must be a folder"):
        mini.make_mini(tmp_path / "file")
    assert main(["make-mini", "--out", str(tmp_path / "file")]) == 2
    assert "must be a folder" in capsys.readouterr().err
