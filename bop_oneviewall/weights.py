"""Finding and loading refiner / scorer weights (never downloads anything).

Layout of a weights folder, as FoundationPose ships it (``weights/`` in its repository)::

    WEIGHTS_DIR/2023-10-28-18-33-37/model_best.pth   refiner  (RefineNet, width 1)
    WEIGHTS_DIR/2024-01-11-20-02-45/model_best.pth   scorer   (ScoreNet, width 1)

Checkpoints written by ``bop-oneviewall train`` use the same file name in folders named by
:func:`run_folder_name`; the small-width CPU variants use their own folder names
(``oneviewall-refine-w0.125`` ...), and carry their width in the file (``"width"`` key), so that
they are never confused with the full layout.

A ``model_best.pth`` may hold the state dict itself, or a dict with it under ``"model"`` (or
``"state_dict"``), and its keys may carry a ``module.`` prefix (DataParallel); all are accepted.
Loading is ``strict=True``: a layout mismatch is an error naming the missing / unexpected keys.
"""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import torch
import yaml
from torch import nn

from .crops import CROP_SIZE
from .errors import BopInputError
from .io import atomic_path
from .networks import RefineNet, ScoreNet

#: FoundationPose's run folders for its public checkpoints
FOUNDATIONPOSE_FOLDERS = {"refine": "2023-10-28-18-33-37", "score": "2024-01-11-20-02-45"}
CHECKPOINT_NAME = "model_best.pth"
#: environment variable consulted when no weights folder is given
ENV_VAR = "BOP_ONEVIEWALL_WEIGHTS"

OBTAIN_HINT = (
    "The refiner/scorer weights are FoundationPose's public checkpoints (licensed separately, not shipped "
    "here): download the 'weights' folder linked from https://github.com/NVlabs/FoundationPose (README, "
    "'Data prepare'), which holds 2023-10-28-18-33-37/model_best.pth (refiner) and "
    "2024-01-11-20-02-45/model_best.pth (scorer), and pass its path with 'bop-oneviewall run --weights DIR' "
    f"or PipelineConfig(weights_dir=DIR) (or set {ENV_VAR}); or train your own with "
    "'bop-oneviewall train refine|score' (nothing is ever downloaded at run time)."
)

_NETS = {"refine": RefineNet, "score": ScoreNet}


def small_folder_name(kind: str, width: float) -> str:
    """Folder name of a small-width (CPU) checkpoint, e.g. ``oneviewall-refine-w0.125``."""
    return f"oneviewall-{kind}-w{width:g}"


def run_folder_name(kind: str, width: float = 1.0) -> str:
    """Folder a trained checkpoint of ``kind`` ('refine'|'score') and ``width`` is written to / looked up in."""
    _check_kind(kind)
    return FOUNDATIONPOSE_FOLDERS[kind] if width == 1.0 else small_folder_name(kind, width)


def _check_kind(kind: str) -> None:
    if kind not in _NETS:
        raise BopInputError(f"unknown network kind {kind!r}; expected 'refine' or 'score'")


def resolve_checkpoint(kind: str, weights: str | os.PathLike | None = None, width: float | None = None) -> Path:
    """Path of the ``model_best.pth`` for ``kind``.

    ``weights`` may be the checkpoint file itself, its run folder, or a weights folder holding run
    folders (FoundationPose's, or small-width ones). ``None`` uses ``$BOP_ONEVIEWALL_WEIGHTS``.
    With ``width=None`` the full layout is preferred, then any small-width folder present.
    Raises BopInputError naming what is missing, where it was looked for, and how to obtain it.
    """
    _check_kind(kind)
    if weights is None:
        weights = os.environ.get(ENV_VAR)
        if not weights:
            raise BopInputError(f"no weights folder given for the learned {kind} network. " + OBTAIN_HINT)
    root = Path(weights).expanduser()
    if root.is_file():
        return root
    if not root.exists():
        raise BopInputError("weights folder does not exist. " + OBTAIN_HINT, path=root)
    candidates: list[Path] = [root / CHECKPOINT_NAME]
    if width is None or width == 1.0:
        candidates.append(root / FOUNDATIONPOSE_FOLDERS[kind] / CHECKPOINT_NAME)
    if width is not None and width != 1.0:
        candidates.append(root / small_folder_name(kind, width) / CHECKPOINT_NAME)
    if width is None:
        candidates += sorted(root.glob(f"oneviewall-{kind}-w*/{CHECKPOINT_NAME}"))
    for c in candidates:
        if c.is_file():
            # a bare model_best.pth directly in root is only accepted if it holds the right kind
            if c.parent == root and _stored_kind(c) not in (None, kind):
                continue
            return c
    want = f"{run_folder_name(kind, width or 1.0)}/{CHECKPOINT_NAME}"
    raise BopInputError(
        f"missing the {kind} checkpoint {want} (looked for: "
        + ", ".join(str(c) for c in candidates)
        + "). "
        + OBTAIN_HINT,
        path=root,
    )


def _stored_kind(path: Path):
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return None
    return obj.get("kind") if isinstance(obj, dict) and isinstance(obj.get("kind"), str) else None


def extract_state_dict(obj) -> dict[str, torch.Tensor]:
    """State dict from a loaded checkpoint object: the dict itself, or under 'model' / 'state_dict';
    a leading 'module.' is stripped from every key."""
    if isinstance(obj, nn.Module):
        obj = obj.state_dict()
    if not isinstance(obj, dict):
        raise BopInputError(f"checkpoint holds a {type(obj).__name__}, not a state dict")
    for key in ("model", "state_dict"):
        if key in obj and isinstance(obj[key], (dict, nn.Module)):
            return extract_state_dict(obj[key])
    sd = {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not sd:
        raise BopInputError("checkpoint holds no tensors (expected a state dict, possibly under 'model')")
    if all(k.startswith("module.") for k in sd):
        sd = {k[len("module.") :]: v for k, v in sd.items()}
    return sd


def load_network(
    kind: str, weights: str | os.PathLike | None = None, device="cpu", width: float | None = None
) -> nn.Module:
    """Build the ``kind`` network ('refine' -> RefineNet, 'score' -> ScoreNet), load its checkpoint with
    ``strict=True`` and return it in eval mode on ``device``. The width comes from the checkpoint
    (``"width"`` key, written by our trainer) or defaults to 1 (FoundationPose's layout)."""
    path = resolve_checkpoint(kind, weights, width)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupted file, pickle of code objects, ...
        raise BopInputError(f"cannot read checkpoint ({type(e).__name__}: {e})", path=path) from e
    ck_width = float(obj["width"]) if isinstance(obj, dict) and "width" in obj else 1.0
    if width is not None and float(width) != ck_width:
        raise BopInputError(f"checkpoint has width {ck_width:g}, {width:g} was asked for", path=path)
    stored_kind = obj.get("kind") if isinstance(obj, dict) else None
    if isinstance(stored_kind, str) and stored_kind != kind:
        raise BopInputError(f"checkpoint is a {stored_kind!r} network, not {kind!r}", path=path)
    sd = extract_state_dict(obj)
    net = _NETS[kind](width=ck_width)
    # '*.pe' is a fixed buffer; fill it when a checkpoint leaves it out (stand-in weights do)
    for k, v in net.state_dict().items():
        if k.endswith(".pe") and k not in sd:
            sd[k] = v
    try:
        net.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise BopInputError(
            f"checkpoint does not match the {kind} network layout (width {ck_width:g}): {e}", path=path
        ) from e
    if isinstance(obj, dict) and "crop_size" in obj:  # small CPU variants may use smaller crops
        net.crop_size = int(obj["crop_size"])
    ratio = _config_crop_ratio(path.parent / "config.yml")
    if ratio is not None:  # the run's own crop ratio (FoundationPose's config.yml), used by the learned modules
        net.crop_ratio = ratio
    return net.to(device).eval()


def _config_crop_ratio(path: Path):
    """crop_ratio from a run folder's config.yml (FoundationPose writes one next to model_best.pth), or None."""
    if not path.is_file():
        return None
    try:
        cfg = yaml.safe_load(path.read_text())
        v = cfg.get("crop_ratio") if isinstance(cfg, dict) else None
        return float(v) if v is not None else None
    except Exception:  # noqa: BLE001 - an unreadable config leaves the default
        return None


def save_checkpoint(path: str | os.PathLike, net: nn.Module, kind: str, **extra) -> Path:
    """Write ``{"model": state_dict, "kind", "width", **extra}`` atomically (:func:`bop_oneviewall.io.atomic_path`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obj = {
        "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "kind": kind,
        "width": float(getattr(net, "width", 1.0)),
        **extra,
    }
    if getattr(net, "crop_size", CROP_SIZE) != CROP_SIZE:
        obj["crop_size"] = int(net.crop_size)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path


def write_fixture_weights(fixture_dir: str | os.PathLike, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write the FoundationPose-format fixture's deterministic stand-in weights (make_weights.py,
    manifest.json; refine seed 1, score seed 2) as a weights folder laid out like FoundationPose's:
    ``out_dir/2023-10-28-18-33-37/model_best.pth`` and ``out_dir/2024-01-11-20-02-45/model_best.pth``
    (state dict under 'model'). For end-to-end checks of the learned path only (random weights)."""
    fixture_dir = Path(fixture_dir)
    man_path, mw_path = fixture_dir / "manifest.json", fixture_dir / "make_weights.py"
    for p in (man_path, mw_path):
        if not p.is_file():
            raise BopInputError("FoundationPose-format fixture file missing", path=p)
    manifest = json.loads(man_path.read_text())
    spec = importlib.util.spec_from_file_location("_fp_make_weights", mw_path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = {}
    for kind in ("refine", "score"):
        sd = mod.make_weights(manifest[kind]["manifest"], manifest[kind]["seed"])
        net = _NETS[kind]()
        sd = {k: (v if v is not None else net.state_dict()[k]) for k, v in sd.items()}
        net.load_state_dict(sd, strict=True)
        path = Path(out_dir) / FOUNDATIONPOSE_FOLDERS[kind] / CHECKPOINT_NAME
        with atomic_path(path) as tmp:
            torch.save({"model": sd}, tmp)
        out[kind] = path
    return out
