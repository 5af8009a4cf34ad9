"""Mini-splits in the other BOP layout families: gray images (ITODD), tif images, a sensor split type
(``test_primesense`` + ``camera_primesense.json``, T-LESS / HB), depth in 0.1 mm units per image
(``depth_scale`` 0.1 in scene_camera.json, YCB-V / T-LESS), several test scenes; and sets under the
toolkit's own names (``tless``, ``itodd``, ``ycbv``: its camera_uw.json, two scenes, depth_scale 0.1
per image; ``hb``: test_primesense at 640 x 480) in exactly the layout the official toolkit reads,
for the differential tests against it.

``make_layout(DIR, layout, seed)`` (``bop-oneviewall make-mini --layout NAME``) writes::

    DIR/<dataset>/   camera[_<type>].json  test_targets_bop19.json  models/ models_eval/
                     [dataset_params.json]     (the custom names only: the toolkit's names use its table)
                     test[_<type>]/<scene:06d>/  rgb/ | gray/  depth/  mask/ mask_visib/  scene_*.json
                     train/000001/             reference views (objects set apart; the custom names only)
    DIR/detections/sim-cnos_<dataset>-test.json

The scenes are the mini-split's (the same four objects, :mod:`.scene` / :mod:`.render` /
:mod:`.sensor`: plane, Kinect-like depth noise, shading) rendered with the layout's camera and image
size. The toolkit's datasets list more objects than four: there the four objects take ids the
toolkit treats as symmetric and as not (for the ADD(-S) ``ad`` error) and every other id of the
dataset gets a copy of the L-shaped object as its model (the toolkit loads every model of the
dataset), never placed in a scene.

Deterministic: everything drawn from numpy generators seeded with (seed, layout, scene, ...), the
renders in float64 on one torch thread; depth is integer (mm, or 0.1 mm units) before it is written.
Published atomically (written under a temporary name, renamed when complete).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ...formats.dataset_catalog import DATASET_PARAMS
from ...formats.detections import write_detections
from .files import _models_info, _write_json, write_ply
from .generate import MiniSplit, _check_out_dir, _targets
from .meshes import make_objects
from .render import _render_scene
from .scene import _place_objects, _sample_cameras
from .simulated_detections import _simulate_detections

LAYOUT_VERSION = 1  # bumped when the files of a layout change for a given seed


@dataclass(frozen=True)
class Layout:
    """One layout family. ``K`` (3,3) px, ``im_size`` (width, height) px, ``depth_scale`` mm per
    depth-image unit (written per image in scene_camera.json), ``dist_mm`` camera distances."""

    key: str
    dataset: str
    im_size: tuple[int, int]
    K: tuple[tuple[float, ...], ...]
    modality: str = "rgb"  # rgb | gray
    image_ext: str = ".png"  # .png | .tif
    depth_ext: str = ".png"
    depth_scale: float = 1.0
    split_type: str | None = None
    scene_ids: tuple[int, ...] = (1,)
    n_images: int = 3  # per scene
    obj_ids: tuple[int, ...] = (1, 2, 3, 4)  # ids of the cone, ridge box, L-shape, capsule
    vsd_delta_mm: float = 15.0
    dist_mm: tuple[float, float] = (500.0, 800.0)
    camera_depth_scale: float = 1.0  # camera[_type].json's (the per-image value wins)
    train: bool = True
    camera_file: str | None = None  # the dataset camera file's name when not camera[_type].json (YCB-V)

    @property
    def toolkit_name(self) -> bool:
        """Named as a dataset of the toolkit (its parameters come from its table, not a JSON)."""
        return self.dataset in DATASET_PARAMS

    @property
    def split_dir(self) -> str:
        return "test" if self.split_type is None else f"test_{self.split_type}"


_K_QVGA = ((286.2057, 0.0, 162.63055), (0.0, 286.785215, 121.020495), (0.0, 0.0, 1.0))
_K_TLESS = ((1075.65, 0.0, 361.2), (0.0, 1073.9, 272.3), (0.0, 0.0, 1.0))  # a Primesense at 720 x 540
_K_ITODD = ((1144.82, 0.0, 650.5), (0.0, 1147.14, 484.1), (0.0, 0.0, 1.0))  # the mini camera x4 at 1280 x 960
_K_HB = ((537.4799, 0.0, 318.8965), (0.0, 536.1447, 238.3781), (0.0, 0.0, 1.0))  # HB's Primesense
_K_YCBV = ((1066.778, 0.0, 312.9869), (0.0, 1067.487, 241.3109), (0.0, 0.0, 1.0))  # YCB-V's camera_uw

LAYOUTS: dict[str, Layout] = {
    lay.key: lay
    for lay in [
        # ITODD-like: one-channel gray images, its own VSD delta (5 mm)
        Layout("gray", "minigray", (320, 240), _K_QVGA, modality="gray", vsd_delta_mm=5.0),
        # tif images (RGB and depth)
        Layout("tif", "minitif", (320, 240), _K_QVGA, image_ext=".tif", depth_ext=".tif"),
        # a sensor split type: test_primesense/ and camera_primesense.json, depth in 0.1 mm
        Layout("primesense", "miniprime", (320, 240), _K_QVGA, depth_scale=0.1, split_type="primesense"),
        # YCB-V-like: several test scenes, depth_scale 0.1 per image (camera.json says 1.0)
        Layout("multiscene", "minimulti", (320, 240), _K_QVGA, depth_scale=0.1, scene_ids=(48, 49, 50), n_images=1),
        # the toolkit's names, for the differential tests (no train split: scored, not run)
        Layout(
            "tless",
            "tless",
            (720, 540),
            _K_TLESS,
            depth_scale=0.1,
            split_type="primesense",
            scene_ids=(1, 2),
            n_images=2,
            obj_ids=(1, 5, 9, 13),  # T-LESS: every object is in the toolkit's ADI list
            dist_mm=(650.0, 900.0),
            camera_depth_scale=0.1,
            train=False,
        ),
        Layout(
            "itodd",
            "itodd",
            (1280, 960),
            _K_ITODD,
            modality="gray",
            image_ext=".tif",
            depth_ext=".tif",
            n_images=3,
            obj_ids=(2, 3, 1, 6),  # 2, 3 in the toolkit's ADI list (cone, ridge box); 1, 6 not
            vsd_delta_mm=5.0,
            dist_mm=(640.0, 780.0),
            train=False,
        ),
        Layout(
            "ycbv",
            "ycbv",
            (640, 480),
            _K_YCBV,
            depth_scale=0.1,  # per image; camera_uw.json says 1.0
            scene_ids=(48, 49),
            n_images=2,
            obj_ids=(13, 16, 2, 5),  # 13, 16 in the toolkit's ADI list (cone, ridge box); 2, 5 not
            dist_mm=(650.0, 900.0),
            train=False,
            camera_file="camera_uw.json",
        ),
        Layout(
            "hb",
            "hb",
            (640, 480),
            _K_HB,
            split_type="primesense",
            scene_ids=(3,),
            n_images=3,
            obj_ids=(6, 10, 1, 2),  # 6, 10 in the toolkit's ADI list (cone, ridge box); 1, 2 not
            dist_mm=(600.0, 850.0),
            train=False,
        ),
    ]
}


def _seed(seed: int, layout: Layout, *extra: int) -> list[int]:
    return [int(seed), zlib.crc32(layout.key.encode()), *map(int, extra)]


def _objects(layout: Layout):
    """The four mini objects under the layout's ids, and the filler models of the dataset's other ids."""
    base = make_objects()
    placed = [dataclasses.replace(o, obj_id=i) for o, i in zip(base, layout.obj_ids)]
    all_ids = DATASET_PARAMS[layout.dataset].obj_ids if layout.toolkit_name else layout.obj_ids
    filler = [dataclasses.replace(base[2], obj_id=i, name="filler") for i in all_ids if i not in layout.obj_ids]
    return placed, sorted(placed + filler, key=lambda o: o.obj_id)


def _render(layout: Layout, objects, seed: int):
    """{scene_id: [_ImageGT]} of the test scenes and the train images (None without train)."""
    K = np.array(layout.K, dtype=np.float64)
    W, H = layout.im_size
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scenes = {}
        for sid in layout.scene_ids:
            rng = np.random.default_rng(_seed(seed, layout, sid, 0))
            pl = _place_objects(objects, rng, radius_mm=80.0, gap_mm=4.0)
            cams = _sample_cameras(pl, rng, layout.n_images, (30.0, 60.0), layout.dist_mm, 8, K, W, H)
            scenes[sid] = _render_scene(pl, cams, K, W, H, _seed(seed, layout, sid, 1))
        train = None
        if layout.train:
            rng = np.random.default_rng(_seed(seed, layout, 0, 2))
            ring = [(150.0 * np.cos(a), 150.0 * np.sin(a)) for a in np.arange(len(objects)) * 2 * np.pi / len(objects)]
            pl = _place_objects(objects, rng, 0.0, 4.0, fixed_xy=ring, down_first=True)
            cams = _sample_cameras(pl, rng, 3, (35.0, 55.0), (550.0, 700.0), 4, K, W, H, separate=True)
            train = _render_scene(pl, cams, K, W, H, _seed(seed, layout, 0, 3))
    finally:
        torch.set_num_threads(threads)
    return scenes, train


def _gray(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 -> (H,W) uint8 luminance, integer arithmetic (ITU-R 601 weights x 1000)."""
    x = rgb.astype(np.int64)
    return ((299 * x[..., 0] + 587 * x[..., 1] + 114 * x[..., 2] + 500) // 1000).astype(np.uint8)


def _imwrite(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> BGR for OpenCV
    # TIFF uncompressed (OpenCV's default is LZW, which readers without a codec library, such as the
    # toolkit's tifffile without imagecodecs, refuse)
    params = [cv2.IMWRITE_TIFF_COMPRESSION, 1] if path.suffix == ".tif" else []
    if not cv2.imwrite(str(path), np.ascontiguousarray(img), params):
        raise OSError(f"cannot write {path}")


def _write_layout_scene(scene_dir: Path, images, layout: Layout) -> None:
    """One scene folder in the layout's modality, extensions and depth units."""
    cams, gts, infos = {}, {}, {}
    folder = "gray" if layout.modality == "gray" else "rgb"
    for im_id, img in enumerate(images):
        pix = _gray(img.rgb) if layout.modality == "gray" else img.rgb
        _imwrite(scene_dir / folder / f"{im_id:06d}{layout.image_ext}", pix)
        # img.depth is integer mm; in units of depth_scale (0.1 mm: x 10), still integer
        units = np.round(img.depth.astype(np.int64) / layout.depth_scale).astype(np.int64)
        if units.max() > 65535:
            raise RuntimeError(f"make-mini --layout {layout.key}: depth beyond the uint16 range")
        _imwrite(scene_dir / "depth" / f"{im_id:06d}{layout.depth_ext}", units.astype(np.uint16))
        for gt_id, (m, mv) in enumerate(zip(img.masks, img.masks_visib)):
            _imwrite(scene_dir / "mask" / f"{im_id:06d}_{gt_id:06d}.png", m.astype(np.uint8) * 255)
            _imwrite(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", mv.astype(np.uint8) * 255)
        cams[str(im_id)] = {**img.cam, "depth_scale": layout.depth_scale}
        gts[str(im_id)] = img.gts
        infos[str(im_id)] = img.info
    _write_json(scene_dir / "scene_camera.json", cams)
    _write_json(scene_dir / "scene_gt.json", gts)
    _write_json(scene_dir / "scene_gt_info.json", infos)


def _write_layout(root: Path, layout: Layout, placed, models, scenes, train, seed: int) -> list[dict]:
    K = np.array(layout.K)
    W, H = layout.im_size
    cam_name = layout.camera_file or (
        "camera.json" if layout.split_type is None else f"camera_{layout.split_type}.json"
    )
    cam = {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": layout.camera_depth_scale, "fx": K[0, 0], "fy": K[1, 1]}
    _write_json(root / cam_name, {**{k: float(v) for k, v in cam.items()}, "height": H, "width": W})
    if not layout.toolkit_name:
        _write_json(
            root / "dataset_params.json",
            {
                "obj_ids": [o.obj_id for o in models],
                "im_size": [W, H],
                "vsd_delta_mm": layout.vsd_delta_mm,
                "symmetric_obj_ids": [o.obj_id for o in placed if o.symmetries_discrete or o.symmetries_continuous],
                "test_split_type": layout.split_type,
                "modality": layout.modality,
                "image_ext": layout.image_ext,
                "depth_ext": layout.depth_ext,
                "seed": int(seed),
                "layout": layout.key,
                "layout_version": LAYOUT_VERSION,
            },
        )
    minfo = _models_info(models)
    for folder in ("models", "models_eval"):
        for o in models:
            write_ply(root / folder / f"obj_{o.obj_id:06d}.ply", o)
        _write_json(root / folder / "models_info.json", minfo)
    targets = []
    for sid, imgs in scenes.items():
        _write_layout_scene(root / layout.split_dir / f"{sid:06d}", imgs, layout)
        targets += _targets(imgs, sid)
    if train is not None:
        _write_layout_scene(root / "train" / "000001", train, layout)
    _write_json(root / "test_targets_bop19.json", targets)
    return targets


def detections_name(dataset: str) -> str:
    return f"sim-cnos_{dataset}-test.json"


def make_layout(out_dir, layout: str, seed: int = 0) -> MiniSplit:
    """Write the mini-split of ``layout`` (a key of :data:`LAYOUTS`) under ``out_dir`` (see the module
    docstring); ``MiniSplit.root`` is ``out_dir / <dataset>``. The same seed gives the same files."""
    if layout not in LAYOUTS:
        from ...errors import BopInputError

        raise BopInputError(f"make-mini: unknown layout '{layout}' (known: {', '.join(LAYOUTS)})")
    lay = LAYOUTS[layout]
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, 1, 1)
    placed, models = _objects(lay)
    scenes, train = _render(lay, placed, seed)
    dets = []
    for sid, imgs in scenes.items():
        dets += _simulate_detections(imgs, sid, list(lay.obj_ids), np.random.default_rng(_seed(seed, lay, sid, 4)))
    tmp = out_dir / f".make-layout-tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        targets = _write_layout(tmp / lay.dataset, lay, placed, models, scenes, train, seed)
        write_detections(tmp / "detections" / detections_name(lay.dataset), dets)
        final_root = out_dir / lay.dataset
        if final_root.exists():
            shutil.rmtree(final_root)
        os.replace(tmp / lay.dataset, final_root)
        (out_dir / "detections").mkdir(exist_ok=True)
        final_det = out_dir / "detections" / detections_name(lay.dataset)
        os.replace(tmp / "detections" / detections_name(lay.dataset), final_det)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    n_images = sum(len(v) for v in scenes.values())
    return MiniSplit(out_dir, final_root, final_det, n_images, len(targets), len(dets))


def layout_fingerprint(root) -> str:
    """sha256 (hex) of what the scores of a layout's set hang on, in a form exact on any CPU: the
    targets, the models' diameters and symmetries (rounded to 1e-6 mm) and every test scene's GT poses
    (R rounded to 1e-9, t to 1e-6 mm), in scene and image order. The renders (depth, masks,
    visib_fract) are left out: they may differ within float rounding across CPUs."""
    import json

    root = Path(root)
    h = hashlib.sha256()

    def put(*parts) -> None:
        h.update((" ".join(map(str, parts)) + "\n").encode())

    for t in json.loads((root / "test_targets_bop19.json").read_text()):
        put("target", t["scene_id"], t["im_id"], t["obj_id"], t["inst_count"])
    for obj_id, info in sorted(json.loads((root / "models_eval" / "models_info.json").read_text()).items()):
        sym = [np.round(np.asarray(s, np.float64), 6).tolist() for s in info.get("symmetries_discrete", [])]
        put("model", obj_id, f"{info['diameter']:.6f}", sym, info.get("symmetries_continuous", []))
    for split in sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("test")):
        for f in sorted(split.glob("*/scene_gt.json")):
            for im_id, gts in sorted(json.loads(f.read_text()).items(), key=lambda kv: int(kv[0])):
                for g in gts:
                    R = " ".join(f"{v:.9f}" for v in g["cam_R_m2c"])
                    t = " ".join(f"{v:.6f}" for v in g["cam_t_m2c"])
                    put("gt", split.name, f.parent.name, im_id, g["obj_id"], R, t)
    return h.hexdigest()
