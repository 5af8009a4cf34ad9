"""Fit the evidence score's weights on a choice set and check them on other files.

The CSV score of an estimate is s = det ** a * g, g = sigmoid(bias + w . x) in (0, 1), x = (pose_score,
the evidence terms of bop_oneviewall/score/evidence.py, and optionally the cross-object overlap).
Fitted by maximising, over the groups of K estimates of one (image, object) whose qualities differ, the
expected quality of the estimate a softmax over log s would pick (a smooth stand-in for "the top
estimate is the best one"), with an L2 penalty on w; ``a`` on a grid.

    python results/lmo-dev/fit_gate.py --fit A.pkl [B.pkl ...] --check C.pkl [...] [--l2 0.02] [--terms ...]

FEATURES.pkl: from evidence_features.py. Prints the weights and, per file, the mean quality of the
top-scored estimate per group for today's score, the fitted one and the oracle.
"""

from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from bop_oneviewall.score.evidence import EVIDENCE_TERMS  # noqa: E402


def load(paths) -> list[dict]:
    rows = []
    for p in paths:
        with open(p, "rb") as f:
            rows += [{**r, "src": Path(p).stem} for r in pickle.load(f)]
    return rows


def overlaps(rows: list[dict], strength: np.ndarray) -> np.ndarray:
    """Per row: the fraction of its claim also claimed by a stronger row of another object (same image)."""
    out = np.zeros(len(rows))
    by_img: dict = {}
    for i, r in enumerate(rows):
        by_img.setdefault((r["src"], r["scene_id"], r["im_id"]), []).append(i)
    for idx in by_img.values():
        claims = {i: np.unpackbits(rows[i]["claim"])[: int(np.prod(rows[i]["shape"]))].astype(bool) for i in idx}
        for i in idx:
            n = claims[i].sum()
            st = [j for j in idx if rows[j]["obj_id"] != rows[i]["obj_id"] and strength[j] > strength[i]]
            if n >= 20 and st:
                out[i] = (claims[i] & np.any([claims[j] for j in st], axis=0)).sum() / n
    return out


def design(rows, terms) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    det = np.clip(np.array([r["det_score"] for r in rows]), 1e-6, 1.0)
    cols = []
    for k in terms:
        cols.append([r[k] for r in rows])
    X = np.nan_to_num(np.array(cols, dtype=np.float64).T.reshape(len(rows), len(terms)))
    return det, X, np.nan_to_num(np.array([r["quality"] for r in rows]))


def groups(rows, q, min_spread=0.0):
    g: dict = {}
    for i, r in enumerate(rows):
        g.setdefault((r["src"], r["scene_id"], r["im_id"], r["obj_id"]), []).append(i)
    return [np.array(v) for v in g.values() if len(v) >= 2 and np.ptp(q[v]) > min_spread]


def log_gate(z):
    return -np.logaddexp(0.0, -z)


def objective(w, a, det, X, q, grp, l2):
    u = a * np.log(det) + log_gate(w[0] + X @ w[1:])
    s = 0.0
    for idx in grp:
        p = np.exp(u[idx] - np.logaddexp.reduce(u[idx]))
        s -= float(p @ q[idx])
    return s / max(len(grp), 1) + l2 * float(np.sum(w[1:] ** 2))


def bce(w, X, q, l2):
    """Mean binary cross-entropy of g = sigmoid(w0 + X w) against the qualities q in [0, 1] (soft
    labels: g is fitted to predict the estimate's own recall, a calibrated probability)."""
    z = w[0] + X @ w[1:]
    return float(np.mean(np.logaddexp(0.0, z) - q * z)) + l2 * float(np.sum(w[1:] ** 2))


def picked(u, q, grp) -> float:
    """Mean quality of the top-u estimate per group (all groups with K >= 2)."""
    return float(np.mean([q[idx[np.argmax(u[idx])]] for idx in grp])) if grp else float("nan")


def today(rows) -> np.ndarray:
    return np.array([r["score"] for r in rows])


def fitted_u(w, a, det, X):
    return a * np.log(det) + log_gate(w[0] + X @ w[1:])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fit", nargs="+", required=True)
    p.add_argument("--check", nargs="*", default=[])
    p.add_argument("--l2", type=float, default=0.02)
    p.add_argument("--terms", nargs="*", default=["pose_score", *EVIDENCE_TERMS])
    p.add_argument("--overlap", action="store_true", help="add the cross-object overlap as a term")
    p.add_argument("--exponents", default="1,2,3")
    p.add_argument("--pointwise", action="store_true", help="fit g to each estimate's quality (calibrated), a = 3")
    args = p.parse_args(argv)
    terms = list(args.terms) + (["overlap"] if args.overlap else [])

    def prep(rows):
        if args.overlap:
            ov = overlaps(rows, today(rows))
            for r, o in zip(rows, ov):
                r["overlap"] = float(o)
        return rows

    rows = prep(load(args.fit))
    det, X, q = design(rows, terms)
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Xs = (X - mu) / sd
    grp = groups(rows, q, 0.02)
    best = None
    if args.pointwise:
        res = minimize(bce, np.zeros(1 + X.shape[1]), args=(Xs, q, args.l2), method="L-BFGS-B")
        best = (res.fun, 3.0, res.x)
        print(f"pointwise: bce {res.fun:.4f}")
    for a in [] if args.pointwise else (float(x) for x in args.exponents.split(",")):
        w0 = np.zeros(1 + X.shape[1])
        res = minimize(objective, w0, args=(a, det, Xs, q, grp, args.l2), method="L-BFGS-B")
        if best is None or res.fun < best[0]:
            best = (res.fun, a, res.x)
        print(f"a={a:g}: objective {res.fun:.4f}")
    _, a, ws = best
    # back to raw units: z = b + sum w_k (x_k - mu_k) / sd_k
    w_raw = ws[1:] / sd
    b_raw = ws[0] - float(np.sum(ws[1:] * mu / sd))
    print(f"fit on {len(grp)} groups ({len(rows)} rows); exponent a = {a:g}; bias = {b_raw:.4f}")
    for k, v in zip(terms, w_raw):
        print(f"  w_{k} = {v:.4f}")
    for path in [*args.fit, *args.check]:
        rr = prep(load([path]))
        d, x, qq = design(rr, terms)
        gg = groups(rr, qq)
        u_fit = a * np.log(d) + log_gate(b_raw + x @ w_raw)
        oracle = float(np.mean([qq[idx].max() for idx in gg])) if gg else float("nan")
        print(
            f"{Path(path).stem}: {len(gg)} groups with K >= 2: top quality today {picked(np.log(today(rr) + 1e-12), qq, gg):.4f},"
            f" fitted {picked(u_fit, qq, gg):.4f}, oracle {oracle:.4f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
