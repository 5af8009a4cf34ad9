"""The fixed facts of every dataset the official BOP toolkit knows (its ``dataset_params.py`` at the
pinned commit cea62d65, and the VSD deltas of its ``eval_bop19_pose.py``), written as data.

One :class:`DatasetParams` per name. Units: millimetres (depth ranges, VSD delta) and pixels (image
sizes, ``(width, height)``). The values are held against a record made from the toolkit itself
(``tests/data/toolkit_dataset_params.json``, by ``tests/data/make_toolkit_dataset_params.py``) by
``tests/adapter/test_dataset_catalog.py``; nothing here imports the toolkit.

Layouts: ``classic`` datasets keep one image folder per modality (``rgb/`` or ``gray/``, ``depth/``) and
one ``scene_camera.json`` / ``scene_gt.json`` per scene; the BOP-Industrial and HOT3D datasets
(``ipd``, ``xyzibd``, ``itoddmv``, ``hot3d``) are ``multi-sensor``: one folder and one annotation file
per sensor (``rgb_photoneo/``, ``scene_camera_photoneo.json``), described by :class:`SensorParams`.
This project's reader reads the classic layout; :func:`unsupported_reason` says why it cannot run or
score a dataset (no depth: HOT3D; the multi-sensor layout).

Names: BOP19 core datasets :data:`BOP19_CORE`; BOP-H3 (BOP 2024 model-free track, the toolkit's names
``hot3d``, ``hopev2``, ``handal``) :data:`BOP_H3`; ``hbs`` is the BOP19/20 subset of HB and lives in
the ``hb/`` folder.
"""

from __future__ import annotations

from dataclasses import dataclass

#: the pose-error types the toolkit's eval_calc_errors accepts for a classic dataset
ALL_ERROR_TYPES = ("ad", "add", "adi", "vsd", "mssd", "mspd", "cus", "proj")
#: what it accepts for the multi-sensor datasets (no VSD: their depth, if any, is of another sensor)
NO_VSD_ERROR_TYPES = ("ad", "add", "adi", "mssd", "mspd")

#: the seven datasets averaged by the BOP19-23 ranking (BOP19 AR)
BOP19_CORE = ("lmo", "tless", "tudl", "icbin", "itodd", "hb", "ycbv")
#: BOP 2024's model-free (onboarding) datasets, as the toolkit names them
BOP_H3 = ("hot3d", "hopev2", "handal")
#: common spellings of the dataset names -> the toolkit's name (for error messages, never a folder)
ALIASES = {
    "lm-o": "lmo",
    "linemod": "lm",
    "linemod-occluded": "lmo",
    "t-less": "tless",
    "tud-l": "tudl",
    "ic-bin": "icbin",
    "ic-mi": "icmi",
    "tyo-l": "tyol",
    "ru-apc": "ruapc",
    "mvtec-itodd": "itodd",
    "homebrewed": "hb",
    "hbd": "hb",
    "ycb-v": "ycbv",
    "ycb-video": "ycbv",
    "hope-v2": "hopev2",
    "hope2": "hopev2",
    "hot-3d": "hot3d",
}


@dataclass(frozen=True)
class SensorParams:
    """One sensor of a multi-sensor dataset: its image modalities (``rgb``, ``gray``, ``gray1``,
    ``depth``, ``aolp``, ...), the image size ``(width, height)`` px of each, the images' file
    extension, and (HOT3D) the half-open runs ``[start, stop)`` of test scene ids it recorded."""

    name: str
    modalities: tuple[str, ...]
    im_sizes: tuple[tuple[str, tuple[int, int]], ...]
    ext: str = ".png"
    eval_modality: str | None = None
    test_scene_runs: tuple[tuple[int, int], ...] = ()

    def im_size(self, modality: str) -> tuple[int, int]:
        return dict(self.im_sizes)[modality]


@dataclass(frozen=True)
class DatasetParams:
    """Fixed facts of one BOP dataset (the first seven fields keep their order: positional use).

    - ``obj_ids``; ``im_size`` (width, height) px of the evaluated test images; ``vsd_delta_mm`` the
      VSD misalignment tolerance (the toolkit's 15 mm, 5 mm for ITODD; the toolkit lists none for the
      datasets it does not score with VSD: there the 15 mm is ours, see ``toolkit_vsd``);
      ``symmetric_obj_ids`` the objects scored with ADI by the ADD(-S) ``ad`` error;
      ``test_split_type`` the default sensor of the test split (folder ``test_<type>``);
      ``depth_range_mm`` the range of camera-object distances of the test split (None: not given;
      recorded as the toolkit gives it and read from ``dataset_params.json``, the method uses none).
    - ``folder``: the folder under BOP_PATH (``hbs`` -> ``hb``; None = the name).
    - ``test_split_types``: every sensor of the test split with its image size (T-LESS, HB).
    - ``test_scene_runs``: the test scene ids as half-open runs ``[start, stop)``.
    - ``modality``: ``rgb`` | ``gray`` (the evaluated images), ``image_ext`` / ``depth_ext``: their
      file extension (``depth_ext`` None: the dataset has no depth images).
    - ``camera_file``: the dataset camera file the toolkit reads (None: HOT3D has none).
    - ``models_dir``: the toolkit's default models folder (T-LESS: ``models_cad``); scoring reads
      ``models_eval/``.
    - ``error_types``: pose errors the toolkit computes for it; ``toolkit_vsd``: whether the
      toolkit's eval_bop19_pose lists a VSD delta for it (else its BOP19 eval cannot run there).
    - ``sensors`` / ``eval_sensor``: the multi-sensor layout (empty = classic).
    - ``test_gt_public``: whether the test GT is published (else only the BOP server scores it; not
      from the toolkit: the BOP site's statement).
    """

    name: str
    obj_ids: tuple[int, ...]
    im_size: tuple[int, int]
    vsd_delta_mm: float = 15.0
    symmetric_obj_ids: tuple[int, ...] = ()
    test_split_type: str | None = None
    depth_range_mm: tuple[float, float] | None = None
    folder: str | None = None
    test_split_types: tuple[tuple[str, tuple[int, int]], ...] = ()
    test_scene_runs: tuple[tuple[int, int], ...] = ()
    modality: str = "rgb"
    image_ext: str = ".png"
    depth_ext: str | None = ".png"
    camera_file: str | None = "camera.json"
    models_dir: str = "models"
    error_types: tuple[str, ...] = ALL_ERROR_TYPES
    toolkit_vsd: bool = True
    sensors: tuple[SensorParams, ...] = ()
    eval_sensor: str | None = None
    test_gt_public: bool = True

    @property
    def layout(self) -> str:
        """``classic`` or ``multi-sensor``."""
        return "multi-sensor" if self.sensors else "classic"

    @property
    def has_depth(self) -> bool:
        """Whether the evaluated test images come with depth (HOT3D: no)."""
        if self.sensors:
            return any("depth" in s.modalities for s in self.sensors if s.name == self.eval_sensor)
        return self.depth_ext is not None

    @property
    def test_scene_ids(self) -> tuple[int, ...]:
        return tuple(i for a, b in self.test_scene_runs for i in range(a, b))

    @property
    def dir_name(self) -> str:
        return self.folder or self.name


def _r(*ids: int) -> tuple[int, ...]:
    """1..n when given one number, else the ids."""
    return tuple(range(1, ids[0] + 1)) if len(ids) == 1 else tuple(ids)


def _runs(*pairs) -> tuple[tuple[int, int], ...]:
    return tuple((int(a), int(b)) for a, b in pairs)


_VGA = (640, 480)
_ITODD_SYM = (2, 3, 4, 5, 7, 8, 9, 11, 12, 14, 17, 18, 19, 23, 24, 25, 27, 28)


def _classic() -> list[DatasetParams]:
    D = DatasetParams
    return [
        D("lm", _r(15), _VGA, 15.0, (3, 7, 10, 11), None, (600.90, 1102.35), test_scene_runs=_runs((1, 16))),
        D(
            "lmo",
            _r(1, 5, 6, 8, 9, 10, 11, 12),
            _VGA,
            15.0,
            (10, 11),
            None,
            (346.31, 1499.84),
            test_scene_runs=_runs((2, 3)),
        ),
        D(
            "tless",
            _r(30),
            (720, 540),
            15.0,
            _r(30),
            "primesense",
            (649.89, 940.04),
            test_split_types=(("primesense", (720, 540)), ("kinect", (720, 540)), ("canon", (2560, 1920))),
            test_scene_runs=_runs((1, 21)),
            camera_file="camera_primesense.json",
            models_dir="models_cad",
        ),
        D("tudl", _r(3), _VGA, 15.0, (), None, (569.88, 1995.27), test_scene_runs=_runs((1, 4))),
        D(
            "tyol",
            _r(21),
            _VGA,
            15.0,
            (3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 15, 16, 17, 18, 19, 21),
            None,
            (499.57, 1246.07),
            test_scene_runs=_runs((1, 22)),
        ),
        D("ruapc", _r(14), _VGA, 15.0, (8, 9, 12, 13), None, (594.41, 739.12), test_scene_runs=_runs((1, 15))),
        D("icmi", _r(6), _VGA, 15.0, (1, 2, 6), None, (509.12, 1120.41), test_scene_runs=_runs((1, 7))),
        D("icbin", _r(2), _VGA, 15.0, (1,), None, (454.56, 1076.29), test_scene_runs=_runs((1, 4))),
        D(
            "itodd",
            _r(28),
            (1280, 960),
            5.0,
            _ITODD_SYM,
            None,
            (638.38, 775.97),
            test_scene_runs=_runs((1, 2)),
            modality="gray",
            image_ext=".tif",
            depth_ext=".tif",
            test_gt_public=False,
        ),
        D(
            "hb",
            _r(33),
            _VGA,
            15.0,
            (6, 10, 11, 12, 13, 14, 18, 24, 29),
            "primesense",
            (438.24, 1416.97),
            test_split_types=(("primesense", _VGA), ("kinect", (1920, 1080))),
            test_scene_runs=_runs((1, 14)),
            camera_file="camera_primesense.json",
            test_gt_public=False,
        ),
        D(
            "hbs",
            _r(1, 3, 4, 8, 9, 10, 12, 15, 17, 18, 19, 22, 23, 29, 32, 33),
            _VGA,
            15.0,
            (10, 12, 18, 29),
            "primesense",
            (438.24, 1416.97),
            folder="hb",
            test_split_types=(("primesense", _VGA), ("kinect", (1920, 1080))),
            test_scene_runs=_runs((3, 4), (5, 6), (13, 14)),
            camera_file="camera_primesense.json",
            toolkit_vsd=False,
            test_gt_public=False,
        ),
        D(
            "ycbv",
            _r(21),
            _VGA,
            15.0,
            (1, 13, 14, 16, 18, 19, 20, 21),
            None,
            (612.92, 1243.59),
            test_scene_runs=_runs((48, 60)),
            camera_file="camera_uw.json",
        ),
        D("hope", _r(28), (1920, 1080), 15.0, (), test_scene_runs=_runs((1, 41))),
        D(
            "hopev2",
            _r(28),
            (1920, 1080),
            15.0,
            (),
            test_scene_runs=_runs((1, 48)),
            toolkit_vsd=False,
            test_gt_public=False,
        ),
        D(
            "handal",
            _r(40),
            (1920, 1440),
            15.0,
            (26, 35, 36, 37, 38, 39, 40),
            test_scene_runs=_runs((11, 72)),
            image_ext=".jpg",
            toolkit_vsd=False,
            test_gt_public=False,
        ),
    ]


def _multi_sensor() -> list[DatasetParams]:
    D, S = DatasetParams, SensorParams
    cam = ("rgb", "aolp", "dolp", "depth")
    return [
        D(
            "hot3d",
            _r(33),
            (1408, 1408),
            15.0,
            (1, 2, 3, 5, 22, 24, 25, 29, 30, 32),
            test_scene_runs=_runs((1288, 1849), (3365, 3832)),
            modality="per-scene",
            image_ext=".jpg",
            depth_ext=None,
            camera_file=None,
            error_types=NO_VSD_ERROR_TYPES,
            toolkit_vsd=False,
            sensors=(
                S(
                    "aria",
                    ("rgb", "gray1", "gray2"),
                    (("rgb", (1408, 1408)), ("gray1", _VGA), ("gray2", _VGA)),
                    ".jpg",
                    "rgb",
                    _runs((3365, 3832)),
                ),
                S(
                    "quest3",
                    ("gray1", "gray2"),
                    (("gray1", (1280, 1024)), ("gray2", (1280, 1024))),
                    ".jpg",
                    "gray1",
                    _runs((1288, 1849)),
                ),
            ),
            eval_sensor="per-scene",
            test_gt_public=False,
        ),
        D(
            "ipd",
            _r(0, 1, 4, 8, 10, 11, 14, 18, 19, 20),
            (2064, 1544),
            15.0,
            (8, 14, 18, 19, 20),
            test_scene_runs=_runs((0, 15)),
            error_types=NO_VSD_ERROR_TYPES,
            toolkit_vsd=False,
            sensors=(
                S("photoneo", ("rgb", "depth"), (("rgb", (2064, 1544)), ("depth", (2064, 1544))), ".png", "rgb"),
                *(S(f"cam{i}", cam, tuple((m, (3840, 2160)) for m in cam), ".png") for i in (1, 2, 3)),
            ),
            eval_sensor="photoneo",
            test_gt_public=False,
        ),
        D(
            "xyzibd",
            _r(1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17),
            (1440, 1080),
            15.0,
            (1, 2, 5, 8, 9, 11, 12, 16, 17),
            test_scene_runs=tuple((a, a + 4) for a in range(1, 75, 5)),
            modality="gray",
            error_types=NO_VSD_ERROR_TYPES,
            toolkit_vsd=False,
            sensors=(
                S("xyz", ("gray", "depth"), (("gray", (1440, 1080)), ("depth", (1440, 1080))), ".png", "gray"),
                S("realsense", ("rgb", "depth"), (("rgb", (1280, 720)), ("depth", (1280, 720))), ".png"),
                S("photoneo", ("gray", "depth"), (("gray", (2064, 1544)), ("depth", (2064, 1544))), ".png"),
            ),
            eval_sensor="xyz",
            test_gt_public=False,
        ),
        D(
            "itoddmv",
            _r(28),
            (1280, 960),
            5.0,
            _ITODD_SYM,
            None,
            (638.38, 775.97),
            test_scene_runs=_runs((1, 2)),
            modality="gray",
            image_ext=".tif",
            depth_ext=".tif",
            error_types=NO_VSD_ERROR_TYPES,
            toolkit_vsd=False,
            sensors=(
                S("3dlong", ("gray", "depth"), (("gray", (1280, 960)), ("depth", (1280, 960))), ".tif", "gray"),
                *(S(f"cam{i}", ("gray",), (("gray", (4224, 2838)),), ".tif") for i in (0, 1, 2)),
            ),
            eval_sensor="3dlong",
            test_gt_public=False,
        ),
    ]


DATASET_PARAMS: dict[str, DatasetParams] = {p.name: p for p in _classic() + _multi_sensor()}


def unsupported_reason(params: DatasetParams) -> str | None:
    """Why this project's RGB-D method and reader cannot run on (or score) a dataset, in one
    sentence; None when they can."""
    if not params.has_depth:
        return (
            f"dataset '{params.name}' has no depth images (its test streams are "
            f"{'/'.join(sorted({m for s in params.sensors for m in s.modalities}))} only); OneViewAll is an "
            "RGB-D method and BOP19 scoring needs depth for VSD, so it cannot run or be scored here"
        )
    if params.layout == "multi-sensor":
        return (
            f"dataset '{params.name}' uses the multi-sensor layout (<split>/<scene>/<modality>_"
            f"{params.eval_sensor}/, scene_camera_{params.eval_sensor}.json), which this reader does not read yet"
        )
    return None


def suggest_name(name: str) -> str | None:
    """The toolkit's name for a common spelling (``T-LESS`` -> ``tless``), None if not known."""
    key = name.strip().lower()
    if key in DATASET_PARAMS and key != name:
        return key
    alias = ALIASES.get(key) or ALIASES.get(key.replace("_", "-"))
    return alias
