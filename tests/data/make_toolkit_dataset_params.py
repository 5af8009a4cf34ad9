"""Record the official BOP toolkit's per-dataset parameters as JSON (tests/data/toolkit_dataset_params.json),
the values tests/adapter/test_dataset_catalog.py holds ours against without the toolkit.

Run in the toolkit's own environment (the toolkit is the measuring instrument, never imported by the project)::

    /work/toolkit/venv/bin/python tests/data/make_toolkit_dataset_params.py /work/toolkit/bop_toolkit \
        tests/data/toolkit_dataset_params.json

It calls the toolkit's ``dataset_params.get_model_params`` / ``get_split_params`` / ``get_camera_params`` (the
last on dummy camera files in a temporary folder, as it reads one) for every dataset name the toolkit lists,
and reads the VSD deltas from ``scripts/eval_bop19_pose.py`` with ``ast`` (the script is not imported: it runs
on import).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def _literal_dict_keys(src: str, func: str, var: str) -> list[str]:
    """Keys of the ``var = {...}[dataset_name]`` dict literal in function ``func``."""
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.FunctionDef) and node.name == func:
            for sub in ast.walk(node):
                if isinstance(sub, ast.Assign) and any(getattr(t, "id", None) == var for t in sub.targets):
                    value = sub.value.value if isinstance(sub.value, ast.Subscript) else sub.value
                    return [ast.literal_eval(k) for k in value.keys]
    raise SystemExit(f"{var} not found in {func}")


def _vsd_deltas(script: Path) -> dict:
    """The ``"vsd_deltas": {...}`` literal of eval_bop19_pose.py's parameters."""
    for node in ast.walk(ast.parse(script.read_text())):
        if isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if isinstance(k, ast.Constant) and k.value == "vsd_deltas":
                    return ast.literal_eval(v)
    raise SystemExit("vsd_deltas not found")


def _jsonable(v):
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


def _ranges(ids) -> list[list[int]]:
    """Sorted ids as half-open runs [[start, stop), ...] (HOT3D lists ~1000 scenes)."""
    runs: list[list[int]] = []
    for i in sorted(ids):
        if runs and runs[-1][1] == i:
            runs[-1][1] = i + 1
        else:
            runs.append([i, i + 1])
    return runs


def _split(dp, name: str, root: str, split_type):
    p = dp.get_split_params(root, name, "test", split_type)
    out = {
        "split_dir": os.path.basename(p["split_path"]),
        "im_size": _jsonable(p["im_size"]),
        "depth_range": _jsonable(p["depth_range"]),
        "scene_id_runs": _ranges(p["scene_ids"]),
        "im_modalities": _jsonable(p["im_modalities"]),
        "supported_error_types": p["supported_error_types"],
        "eval_sensor": p["eval_sensor"] if not callable(p["eval_sensor"]) else "per-scene",
        "eval_modality": p["eval_modality"] if not callable(p["eval_modality"]) else "per-scene",
    }
    # image file extensions, from the path templates
    exts = {}
    for key, tpath in p.items():
        if key.endswith("_tpath") and "{im_id:06d}" in str(tpath) and not key.startswith(("mask", "scene")):
            exts[key[: -len("_tpath")]] = os.path.splitext(tpath)[1]
    out["image_exts"] = dict(sorted(exts.items()))
    if name == "hot3d":  # the sensor (and so the modality) of a test scene
        out["scene_sensor_ranges"] = {
            s: [min(p[f"test_{s}_scene_ids"]), max(p[f"test_{s}_scene_ids"]) + 1] for s in ("quest3", "aria")
        }
        out["eval_modality_of"] = {s: p[f"{s}_eval_modality"] for s in ("quest3", "aria")}
    return out


def main(toolkit: Path, out: Path) -> None:
    sys.path.insert(0, str(toolkit))
    from bop_toolkit_lib import dataset_params as dp

    src = (toolkit / "bop_toolkit_lib" / "dataset_params.py").read_text()
    names = _literal_dict_keys(src, "get_model_params", "obj_ids")
    vsd = _vsd_deltas(toolkit / "scripts" / "eval_bop19_pose.py")
    test_types = {
        "tless": ["primesense", "kinect", "canon"],
        "hb": ["primesense", "kinect"],
        "hbs": ["primesense", "kinect"],
    }
    commit = subprocess.run(
        ["git", "-C", str(toolkit), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    rec = {}
    with tempfile.TemporaryDirectory() as root:
        cam = {"fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0, "width": 2, "height": 2, "depth_scale": 1.0}
        for name in names:
            d = Path(root) / ("hb" if name == "hbs" else name)
            d.mkdir(exist_ok=True)
            for f in ("camera.json", "camera_primesense.json", "camera_uw.json", "camera_kinect.json"):
                (d / f).write_text(json.dumps(cam))
        for name in names:
            m = dp.get_model_params(root, name)
            m_eval = dp.get_model_params(root, name, "eval")
            try:
                camera_file = os.path.basename(dp.get_camera_params(root, name)["cam_params_path"])
            except ValueError:
                camera_file = None  # hot3d: no global camera file
            r = {
                "obj_ids": m["obj_ids"],
                "symmetric_obj_ids": m["symmetric_obj_ids"],
                "models_dir": os.path.basename(os.path.dirname(m["model_tpath"])),
                "models_eval_dir": os.path.basename(os.path.dirname(m_eval["model_tpath"])),
                "dataset_dir": os.path.basename(os.path.dirname(os.path.dirname(m["model_tpath"]))),
                "camera_file": camera_file,
                "vsd_delta": vsd.get(name),
                "test": _split(dp, name, root, None),
            }
            for t in test_types.get(name, []):
                r.setdefault("test_split_types", {})[t] = _split(dp, name, root, t)
            rec[name] = r
    doc = {
        "toolkit_commit": commit,
        "command": "/work/toolkit/venv/bin/python tests/data/make_toolkit_dataset_params.py "
        "/work/toolkit/bop_toolkit tests/data/toolkit_dataset_params.json",
        "datasets": rec,
    }
    out.write_text(json.dumps(doc, indent=1, sort_keys=False) + "\n")
    print(f"wrote {out}: {len(rec)} datasets at toolkit commit {commit[:8]}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
