"""Reference frames for OneViewAll: one RGB-D view per object with its pose (which defines the
object frame). Three sources:

(a) **a BOP frame**: an instance of the object in a split of a BOP dataset, named per object in a
    references file, or chosen automatically (the most visible instance -- highest ``visib_fract``,
    then ``px_count_visib`` -- in a split the user names, never an image that is being evaluated);
(b) **an external single frame** in the BOP-style layout of ``../shared/data/references/linemod_real``::

        <folder>/obj_{id:06d}/rgb.png      H x W x 3 uint8
                             depth.png    H x W uint16, x depth_scale = mm (0 = invalid)
                             mask.png     H x W, > 0 = object
                             frame.json   cam_K (9, row-major), depth_scale, cam_R_m2c (9, row-major),
                                          cam_t_m2c (3, mm), obj_id (optional, checked)

(c) **a rendered reference** from the CAD model at a fixed, documented viewpoint (see
    :func:`rendered_frame`).

A :class:`ReferenceFrame` holds the raw arrays (units: mm, pixels; pose object-to-camera);
:meth:`ReferenceFrame.to_reference` turns it into the method's ``Reference`` (which cleans the
points, estimates the size and runs the symmetry self-check). :class:`ReferenceProvider` resolves
the ``--references SPEC`` of ``bop-oneviewall run`` and caches one reference per object.

References file format (JSON), keys are object ids::

    {"1": {"split": "train", "scene_id": 1, "im_id": 0, "gt_id": 0},   # a BOP frame (gt_id optional:
     "5": {"folder": "path/to/obj_000005"},                             #   default = the most visible
     "6": "rendered"}                                                   #   instance of the object)

Relative folders are resolved against the file's own folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from .frames import (  # noqa: F401
    ReferenceFrame,
    _check_frame,
    _floats,
    bop_frame,
    external_folder_objects,
    load_single_frame,
    orthonormalize,
    read_references_file,
    select_bop_frames,
)
from .onboarding import pick_frame
from .rendered import (  # noqa: F401
    RENDER_AZIMUTH_DEG,
    RENDER_ELEVATION_DEG,
    _dataset_K,
    look_at_pose,
    rendered_distance_mm,
    rendered_frame,
)

# --------------------------------------------------------------------------------------------
# --references SPEC
# --------------------------------------------------------------------------------------------


def parse_onboarding_spec(spec: str) -> dict[int, str]:
    """``onboarding`` -> {} (every object's frame picked by onboarding.pick_frame);
    ``onboarding:3=obj_000003_up:2,5=7`` -> {3: "obj_000003_up:2", 5: "7"} (frames named per object:
    FOLDER_NAME:IM_ID, or IM_ID in the object's first folder)."""
    out: dict[int, str] = {}
    rest = spec[len("onboarding:") :] if spec.startswith("onboarding:") else ""
    for item in filter(None, rest.replace(" ", "").split(",")):
        obj, sep, frame = item.partition("=")
        if not sep or not obj.isdigit() or not frame:
            raise BopInputError(
                f"--references onboarding: '{item}' is not OBJ_ID=FRAME (FRAME = FOLDER_NAME:IM_ID "
                f"or IM_ID), e.g. onboarding:3=obj_000003_up:2"
            )
        out[int(obj)] = frame
    return out


#: splits searched, in order, by ``--references auto`` (the first that exists is used)
AUTO_SPLITS = ("train", "train_pbr", "train_real", "val")


class ReferenceProvider:
    """Resolves ``--references SPEC`` for a run and caches one frame (and method Reference) per object.

    SPEC: a folder of ``obj_{id:06d}/`` single frames; ``rendered``; a references JSON file;
    ``onboarding[:OBJ=FRAME,...]`` (BOP-H3: a frame of the object's onboarding folders, picked by
    onboarding.pick_frame, or named per object, see :func:`parse_onboarding_spec`);
    ``auto`` (most visible instance in ``ref_split``, default the first existing of AUTO_SPLITS, else the
    evaluated split minus the evaluated images); ``auto:SPLIT``.

    ``get_frame(obj_id)`` -> ReferenceFrame or None (None = no reference for this object, the reason in
    ``missing[obj_id]``); bad reference files raise BopInputError from the loaders, which the run
    reports as a skip.
    """

    def __init__(
        self,
        spec: str,
        dataset: BopDataset,
        *,
        exclude_images: Iterable[tuple[int, int]] = (),
        ref_split: str | None = None,
        bbox_sizes_px: dict[int, list[float]] | None = None,
        render_distance_mm: float | None = None,
        device=None,
    ):
        self.spec = str(spec)
        self.dataset = dataset
        self.exclude = {(int(s), int(i)) for s, i in exclude_images}
        self.bbox_sizes_px = bbox_sizes_px or {}
        self.render_distance_mm = render_distance_mm
        self.device = device
        self.missing: dict[int, str] = {}
        self._frames: dict[int, ReferenceFrame | None] = {}
        self._errors: dict[int, BopInputError] = {}
        self._refs: dict[tuple, object] = {}
        self._auto_choice: dict[int, tuple[int, int, int]] | None = None
        self.entries: dict[int, dict] | None = None
        self.folders: dict[int, Path] | None = None
        self.kind: str
        if self.spec == "rendered":
            self.kind = "rendered"
        elif self.spec == "onboarding" or self.spec.startswith("onboarding:"):
            self.kind = "onboarding"  # BOP-H3 model-free: a frame of the object's onboarding folders
            self.onboarding_frames = parse_onboarding_spec(self.spec)
        elif self.spec == "auto" or self.spec.startswith("auto:"):
            self.kind = "auto"
            self.ref_split = ref_split or (self.spec[5:] if self.spec.startswith("auto:") else None)
        else:
            p = Path(self.spec)
            if p.is_dir():
                self.kind = "folder"
                self.folders = external_folder_objects(p)
            elif p.is_file():
                self.kind = "file"
                self.entries = read_references_file(p)
            else:
                raise BopInputError("--references: not a folder, a file, 'rendered' or 'auto'", p)
        self._split_datasets: dict[str, BopDataset] = {}

    # ---- helpers -----------------------------------------------------------------------------
    def _split_dataset(self, split: str) -> BopDataset:
        if split == self.dataset.split_name or split == self.dataset.split:
            return self.dataset
        if split not in self._split_datasets:
            ds = BopDataset(self.dataset.name, self.dataset.bop_path, split=split)
            if not ds.split_dir.is_dir():
                raise BopInputError(f"reference split '{split}' not found", ds.split_dir)
            self._split_datasets[split] = ds
        return self._split_datasets[split]

    def auto_split(self) -> str:
        """The split ``auto`` takes its frames from."""
        if getattr(self, "ref_split", None):
            return self.ref_split
        for s in AUTO_SPLITS:
            if (self.dataset.root / s).is_dir():
                return s
        return self.dataset.split_name

    def describe(self) -> str:
        if self.kind == "auto":
            s = self.auto_split()
            extra = " (evaluated images excluded)" if self._split_dataset(s) is self.dataset else ""
            return f"auto: most visible instance in split '{s}'{extra}"
        return f"{self.kind}: {self.spec}"

    def _rendered(self, obj_id: int) -> ReferenceFrame:
        ds = self.dataset
        info = ds.models_info.get(int(obj_id))
        if info is None:
            raise BopInputError(f"object {obj_id} not in models_info.json", ds.models_dir(True) / "models_info.json")
        model = ds.model(obj_id)
        K = _dataset_K(ds)
        w, h = ds.params.im_size
        d = rendered_distance_mm(
            info.diameter, K[0, 0], self.bbox_sizes_px.get(int(obj_id), ()), self.render_distance_mm
        )
        return rendered_frame(model, obj_id, K, w, h, distance_mm=d, device=self.device)

    def _auto(self, obj_id: int) -> ReferenceFrame | None:
        ds = self._split_dataset(self.auto_split())
        if self._auto_choice is None:
            excl = self.exclude if ds is self.dataset else set()
            self._auto_choice = select_bop_frames(ds, ds.params.obj_ids, excl)
        choice = self._auto_choice.get(int(obj_id))
        if choice is None:
            self.missing[int(obj_id)] = f"no instance of object {obj_id} in split '{ds.split_name}'" + (
                " outside the evaluated images" if ds is self.dataset else ""
            )
            return None
        return bop_frame(ds, *choice[:2], obj_id, choice[2])

    # ---- public ------------------------------------------------------------------------------
    def get_frame(self, obj_id: int) -> ReferenceFrame | None:
        obj_id = int(obj_id)
        if obj_id in self._errors:  # a bad reference costs its object, and is read once
            raise self._errors[obj_id]
        if obj_id in self._frames:
            return self._frames[obj_id]
        try:
            frame = self._load_frame(obj_id)
        except BopInputError as exc:
            self._errors[obj_id] = exc
            raise
        self._frames[obj_id] = frame
        return frame

    def _load_frame(self, obj_id: int) -> ReferenceFrame | None:
        frame = None
        if self.kind == "rendered":
            frame = self._rendered(obj_id)
        elif self.kind == "auto":
            frame = self._auto(obj_id)
        elif self.kind == "onboarding":
            frame = pick_frame(self.dataset, obj_id, self.onboarding_frames.get(obj_id))
        elif self.kind == "folder":
            folder = self.folders.get(obj_id)
            if folder is None:
                self.missing[obj_id] = f"no obj_{obj_id:06d}/ in {self.spec}"
            else:
                frame = load_single_frame(folder, obj_id)
        else:
            e = self.entries.get(obj_id)
            if e is None:
                self.missing[obj_id] = f"object {obj_id} not in references file {self.spec}"
            elif e["kind"] == "rendered":
                frame = self._rendered(obj_id)
            elif e["kind"] == "folder":
                frame = load_single_frame(e["folder"], obj_id)
            else:
                ds = self._split_dataset(e["split"])
                if ds is self.dataset and (e["scene_id"], e["im_id"]) in self.exclude:
                    raise BopInputError(
                        f"object {obj_id}: reference image {e['scene_id']}/{e['im_id']} is one of the evaluated images",
                        self.spec,
                    )
                frame = bop_frame(ds, e["scene_id"], e["im_id"], obj_id, e["gt_id"])
        return frame

    def get(self, obj_id: int, **kwargs):
        """The method's Reference for ``obj_id`` (cached per object and kwargs), or None."""
        key = (int(obj_id), tuple(sorted(kwargs.items())))
        if key not in self._refs:
            frame = self.get_frame(obj_id)
            if frame is not None and self.device is not None:
                kwargs = {"device": self.device, **kwargs}
            try:
                self._refs[key] = None if frame is None else frame.to_reference(**kwargs)
            except BopInputError as exc:
                self._errors[int(obj_id)] = BopInputError(f"{frame.source}: {exc}")
                raise self._errors[int(obj_id)] from None
        return self._refs[key]
