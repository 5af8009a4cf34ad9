"""Expected scores of the official BOP toolkit on the synthetic ``tless`` and ``itodd`` sets
(bop_toolkit_adapter.sim.mini.layouts), for tests/adapter/test_layouts.py.

    PYTHONPATH=$PWD .venv/bin/python tests/data/make_layout_toolkit_scores.py /work/toolkit/score.sh [NAME ...]

For each set: generate it with ``make_layout(DIR, name, seed=SEED)``, write the perturbed estimates
(tests/layout_estimates.py) to tests/data/perturbed_<name>-test.csv (the toolkit reads the dataset
name from the file name), score them with the toolkit (``score.sh`` bop19 and ``--task add``) and record the
scores with the seed and the commands in tests/data/layout_toolkit_scores.json. NAMEs (default: all
of NAMES) are (re)scored; the record's other sets are kept when its layout version is the current one.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from layout_estimates import perturbed_estimates  # noqa: E402

from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.sim.mini.layouts import LAYOUT_VERSION, layout_fingerprint, make_layout  # noqa: E402
from bop_toolkit_adapter.formats.submission import write_csv  # noqa: E402

SEED = 0
NAMES = ("tless", "itodd", "ycbv", "hb")


def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def main(score_sh: str, names: list[str]) -> None:
    data = REPO / "tests" / "data"
    path = data / "layout_toolkit_scores.json"
    old = json.loads(path.read_text()) if path.is_file() else {}
    rec = {
        "seed": SEED,
        "layout_version": LAYOUT_VERSION,
        "generator": "bop_toolkit_adapter.sim.mini.layouts.make_layout(DIR, NAME, seed=SEED)",
        "command": "PYTHONPATH=$PWD .venv/bin/python tests/data/make_layout_toolkit_scores.py /work/toolkit/score.sh",
        "toolkit": "thodan/bop_toolkit cea62d65, vispy renderer (score.sh: bop19, then --task add)",
        "sets": old.get("sets", {}) if old.get("layout_version") == LAYOUT_VERSION else {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            bop = Path(tmp) / name
            make_layout(bop, name, seed=SEED)
            ds = BopDataset(name, bop)
            csv = data / f"perturbed_{name}-test.csv"
            write_csv(csv, perturbed_estimates(ds, SEED))
            named = Path(tmp) / csv.name
            shutil.copy(csv, named)
            scores = {}
            for task in ("bop19", "add"):
                cmd = [score_sh, "--task", task, str(bop), str(named), str(Path(tmp) / f"out_{name}_{task}")]
                res = subprocess.run(cmd, capture_output=True, text=True)
                if res.returncode != 0:
                    raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-3000:]}")
                scores.update(_last_json(res.stdout))
            rec["sets"][name] = {
                "estimates_csv": csv.name,
                "n_rows": sum(1 for _ in open(csv)) - 1,
                "fingerprint": layout_fingerprint(ds.root),
                "scores": scores,
            }
            print(name, json.dumps(scores), flush=True)
    rec["sets"] = dict(sorted(rec["sets"].items()))
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rec, indent=1) + "\n")
    tmp.replace(path)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:] or list(NAMES))
