"""The fingerprint of a run: everything its results depend on, so that a resume never mixes two.

:func:`run_fingerprint` records the code (package version, git commit, dirty flag and a hash of
the uncommitted diff), the full effective configuration (``dataclasses.asdict`` of the
PipelineConfig), the run's settings, and sha256 content hashes of the inputs read: the detections
file, the references (files read, or for ``rendered``/``auto`` a description plus the hashes of the
files that decide them), and the dataset files (camera, targets, models info, and per evaluated
scene its scene_camera / scene_gt / scene_gt_info). Image files are hashed per image, lazily, in
the cache record (:func:`image_hashes`).

:func:`diff_fingerprints` lists what differs field by field (nested keys dotted).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
from functools import lru_cache
from pathlib import Path
from typing import Iterable

from ..errors import BopInputError

CHUNK = 1 << 20


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 hex digest of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _file_entry(path: Path) -> dict | None:
    path = Path(path)
    if not path.is_file():
        return None
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def _hash_files(paths: Iterable[Path], root: Path) -> dict:
    out = {}
    for p in sorted({Path(p) for p in paths}):
        e = _file_entry(p)
        if e is not None:
            try:
                name = str(p.resolve().relative_to(root.resolve()))
            except ValueError:
                name = str(p.resolve())
            out[name] = e["sha256"]
    return out


@lru_cache(maxsize=1)
def code_version() -> dict:
    """{version, commit, dirty, diff_sha256} of the installed bop_oneviewall (git fields None when
    the package is not in a git work tree)."""
    import bop_oneviewall

    info = {"version": getattr(bop_oneviewall, "__version__", None), "commit": None, "dirty": None, "diff_sha256": None}
    repo = Path(bop_oneviewall.__file__).resolve().parent.parent

    def git(*args):
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, timeout=30, check=True).stdout

    try:
        info["commit"] = git("rev-parse", "HEAD").decode().strip()
        status = git("status", "--porcelain", "--untracked-files=no", "--", "bop_oneviewall", "bop_toolkit_adapter")
        info["dirty"] = bool(status.strip())
        if info["dirty"]:
            diff = git("diff", "HEAD", "--", "bop_oneviewall", "bop_toolkit_adapter")
            info["diff_sha256"] = hashlib.sha256(diff).hexdigest()
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def config_record(config) -> dict:
    """The full effective configuration as JSON data (``dataclasses.asdict``; other objects: vars)."""
    if dataclasses.is_dataclass(config):
        d = dataclasses.asdict(config)
    else:
        d = dict(vars(config)) if hasattr(config, "__dict__") else {"repr": repr(config)}
    return json.loads(json.dumps(d, default=str, sort_keys=True))


def dataset_files(dataset, keys: Iterable[tuple[int, int]]) -> dict:
    """Hashes of the dataset files a run reads besides the images: camera file(s), targets,
    dataset_params, models_info, and scene_camera / scene_gt / scene_gt_info of the scenes of ``keys``."""
    root = Path(dataset.root)
    files = [
        root / "camera.json",
        root / "test_targets_bop19.json",
        root / "dataset_params.json",
        dataset.models_dir(True) / "models_info.json",
    ]
    if getattr(dataset, "split_type", None):
        files.append(root / f"camera_{dataset.split_type}.json")
    for scene_id in sorted({int(s) for s, _ in keys}):
        d = Path(dataset.split_dir) / f"{scene_id:06d}"
        files += [d / "scene_camera.json", d / "scene_gt.json", d / "scene_gt_info.json"]
    return _hash_files(files, root)


def _frame_files(ds, scene_id: int, im_id: int, gt_id: int | None) -> list[Path]:
    """The files a BOP reference frame is read from: the scene's JSON files, rgb, depth, mask_visib."""
    d = Path(ds.split_dir) / f"{int(scene_id):06d}"
    files = [d / n for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")]
    if d.is_dir():
        scene = ds.scene(scene_id)
        files += [p for p in (scene._image_path(("rgb", "gray"), im_id), scene._image_path(("depth",), im_id)) if p]
    pattern = f"{int(im_id):06d}_{int(gt_id):06d}.png" if gt_id is not None else f"{int(im_id):06d}_*.png"
    return files + sorted((d / "mask_visib").glob(pattern))


def references_record(spec: str, references, dataset) -> dict:
    """What decides the references: their kind and description, and hashes of the files read:
    a folder's ``obj_*/`` files; a references file (and its folders and frames); for ``auto`` the
    chosen frame of every object (computed now, as the provider would) and its files; for
    ``rendered`` the models and camera files and the fixed viewpoint."""
    from ..references.provider import RENDER_AZIMUTH_DEG, RENDER_ELEVATION_DEG, select_bop_frames

    kind = getattr(references, "kind", None)
    rec = {
        "spec": str(spec),
        "kind": kind,
        "description": references.describe() if hasattr(references, "describe") else str(references),
    }
    root = Path(dataset.root)
    files: list[Path] = []
    rendered = kind == "rendered"
    if kind == "folder":
        for folder in (references.folders or {}).values():
            files += [p for p in Path(folder).iterdir() if p.is_file()]
    elif kind == "file":
        files.append(Path(spec))
        for e in (references.entries or {}).values():
            if e["kind"] == "folder" and Path(e["folder"]).is_dir():
                files += [p for p in Path(e["folder"]).iterdir() if p.is_file()]
            elif e["kind"] == "rendered":
                rendered = True
            elif e["kind"] == "bop":
                ds = references._split_dataset(e["split"])
                files += _frame_files(ds, e["scene_id"], e["im_id"], e["gt_id"])
    elif kind == "auto":
        ds = references._split_dataset(references.auto_split())
        if references._auto_choice is None:  # the provider's own choice, made once
            excl = references.exclude if ds is references.dataset else set()
            references._auto_choice = select_bop_frames(ds, ds.params.obj_ids, excl)
        rec["choice"] = {str(o): list(c) for o, c in sorted(references._auto_choice.items())}
        for s_id, im_id, gt_id in references._auto_choice.values():
            files += _frame_files(ds, s_id, im_id, gt_id)
    elif kind == "onboarding":
        rec["choice"], onboarding_files = _onboarding_record(references, dataset)
        files += onboarding_files
    if rendered:
        files += [root / "camera.json", dataset.models_dir(True) / "models_info.json"]
        files += sorted(Path(dataset.models_dir(False)).glob("obj_*.ply"))
        rec["render"] = {"elevation_deg": RENDER_ELEVATION_DEG, "azimuth_deg": RENDER_AZIMUTH_DEG}
    rec["files"] = _hash_files(files, root)
    return rec


def _onboarding_record(references, dataset) -> tuple[dict, list[Path]]:
    """BOP-H3 onboarding references: the frame picked per object (the provider's own pick, cached for
    the run) and the files that decide it: every folder's JSON files and the picked frame's images.
    The other frames' images count by name and size (hashing whole onboarding videos would cost more
    than the run), so a replaced frame of another size, or a frame added or removed, is seen."""
    from ..references.onboarding import onboarding_folders

    choice, files = {}, []
    for obj_id, folders in sorted(onboarding_folders(dataset).items()):
        listing = []
        for folder in folders:
            files += sorted(folder.glob("*.json"))
            listing += [
                f"{p.relative_to(folder.parent)}:{p.stat().st_size}"
                for p in sorted(folder.rglob("*"))
                if p.is_file() and p.suffix != ".json"
            ]
        try:
            frame = references.get_frame(obj_id)
        except BopInputError as exc:
            choice[str(obj_id)] = {"unusable": str(exc)}
            continue
        info = frame.info if frame is not None else {}
        entry = {
            "source": frame.source if frame is not None else None,
            "listing_sha256": hashlib.sha256("\n".join(listing).encode()).hexdigest(),
        }
        if info.get("folder") is not None:
            d = next(f for f in folders if f.name == info["folder"])
            im, gt = int(info["im_id"]), int(info["gt_id"])
            files += sorted(d.glob(f"rgb/{im:06d}.*")) + sorted(d.glob(f"gray/{im:06d}.*"))
            files += sorted(d.glob(f"depth/{im:06d}.*")) + sorted(d.glob(f"mask_visib/{im:06d}_{gt:06d}.*"))
        choice[str(obj_id)] = entry
    return choice, files


def folder_hashes(path: str | os.PathLike) -> dict:
    """{relative name: sha256} of the files under ``path`` (a weights folder), or of the file itself."""
    path = Path(path)
    if path.is_file():
        return {path.name: sha256_file(path)}
    if not path.is_dir():
        return {}
    return _hash_files([p for p in path.rglob("*") if p.is_file()], path)


def image_hashes(scene, im_id: int) -> dict:
    """{"rgb": sha256, "depth": sha256} of the image files of one image (None when absent)."""
    out = {}
    for name, folders in (("rgb", ("rgb", "gray")), ("depth", ("depth",))):
        p = scene._image_path(folders, im_id)
        try:
            out[name] = sha256_file(p) if p is not None else None
        except OSError as exc:
            out[name] = f"unreadable: {exc.strerror}"
    return out


def flatten(d, prefix: str = "") -> dict:
    """Nested dicts -> {dotted.key: value} (lists and scalars are leaves)."""
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                out.update(flatten(v, key))
            else:
                out[key] = v
    else:
        out[prefix] = d
    return out


def diff_fingerprints(old: dict, new: dict) -> list[str]:
    """'key: old -> new' for every field that differs (nested keys dotted, sorted)."""
    a, b = flatten(old or {}), flatten(new or {})
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))

    def show(v):
        s = repr(v)
        return s if len(s) <= 80 else s[:77] + "..."

    return [
        f"{k}: {show(a.get(k)) if k in a else '(absent)'} -> {show(b.get(k)) if k in b else '(absent)'}" for k in keys
    ]
