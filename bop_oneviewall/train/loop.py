"""Training loop for the refiner (L_refine) and the scorer (L_conf): Adam, on-the-fly synthetic pairs,
checkpoints in the FoundationPose layout, a learning-curve plot, resumable.

Output folder ``out_dir/<run>/`` with ``<run>`` = ``2023-10-28-18-33-37`` (refine, width 1),
``2024-01-11-20-02-45`` (score, width 1) or ``oneviewall-<kind>-w<width>`` (small CPU variants):

    model_best.pth     {"model": state_dict, "kind", "width", "step", "val_loss"} (lowest validation loss)
    model_last.pth     the same plus "optimizer" and "history": what --resume continues from
    config.yml         the training configuration
    log.jsonl          one line per logged step: step, train loss, val loss, seconds
    learning_curve.png train / validation loss against the step

The same folder is a valid ``weights_dir`` for ``--refiner learned`` / ``--scorer learned``.

Data: every step draws ``objects_per_step`` samples (:func:`bop_oneviewall.train.synth.make_sample`)
seeded by (seed, step, j), so a resumed run sees the same data and, with torch seeded per step,
the same dropout: resuming gives the same weights as an uninterrupted run (on one device).
Validation uses held-out meshes (never drawn for training) at fixed seeds.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import torch
import yaml

from ..config import PipelineConfig
from ..context import build_context
from ..crops import CROP_RATIO, Z_MIN_REFINE_MM, Z_MIN_SCORE_MM, make_pair_inputs
from ..errors import BopInputError
from ..geometry import so3_exp, so3_log
from ..io import atomic_path, atomic_write_json, atomic_write_text
from ..networks import RefineNet, ScoreNet
from ..refine.icp import ICPRefiner
from ..refine.learned import LearnedRefiner, to_centered
from ..weights import CHECKPOINT_NAME, load_network, resolve_checkpoint, run_folder_name, save_checkpoint
from .losses import SIGMA, conf_loss, pose_energy, refine_loss
from .synth import Mesh, SynthConfig, load_mesh_folder, make_sample, pose_errors, procedural_meshes


@dataclass
class TrainConfig:
    """kind 'refine' | 'score'; width 1 = the checkpoint layout, < 1 = small CPU variant.

    meshes: folder of meshes (None = procedural primitives, ``n_meshes`` of them); a fraction
    ``val_fraction`` (at least 1) is held out for validation. Per step: ``objects_per_step`` samples
    with ``hyp_per_object`` hypotheses each (the scorer's group size L). lr: Adam learning rate
    (paper 1e-4). Perturbations: rotation up to ``rot_deg``, translation up to ``trans_frac`` * D.
    """

    kind: str = "refine"
    out_dir: str = "weights"
    meshes: Optional[str] = None
    n_meshes: int = 24
    val_fraction: float = 0.2
    width: float = 0.125
    steps: int = 200
    objects_per_step: int = 4
    hyp_per_object: int = 4
    lr: float = 1e-4
    seed: int = 0
    val_every: int = 25
    n_val: int = 8
    device: str = "cpu"
    sigma: float = SIGMA
    crop_ratio: float = CROP_RATIO
    rot_deg: float = 20.0
    trans_frac: float = 0.10
    height: int = 240
    width_px: int = 320
    focal_px: float = 380.0
    num_threads: Optional[int] = None
    #: transformer dropout in training (None: 0.1 as the checkpoint for width 1, 0 for the small CPU variants)
    dropout: Optional[float] = None
    #: cycle over this many distinct training batches (None = fresh synthetic data at every step);
    #: a small pool is an overfitting check of the optimisation (used by the tests)
    pool: Optional[int] = None
    #: network crop side, px (160 = the checkpoint layout; a multiple of 8 <= 160 for faster CPU variants,
    #: stored in the checkpoint and used by the learned modules at inference)
    crop_size: int = 160

    def __post_init__(self):
        if self.kind not in ("refine", "score"):
            raise BopInputError(f"kind: expected 'refine' or 'score', got {self.kind!r}")
        if self.steps < 0 or self.objects_per_step < 1 or self.hyp_per_object < 1:
            raise BopInputError("steps >= 0, objects_per_step >= 1 and hyp_per_object >= 1 are required")

    @property
    def synth(self) -> SynthConfig:
        return SynthConfig(
            height=self.height,
            width=self.width_px,
            focal_px=self.focal_px,
            rot_deg=self.rot_deg,
            trans_frac=self.trans_frac,
        )

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / run_folder_name(self.kind, self.width)


def split_meshes(cfg: TrainConfig) -> tuple[list[Mesh], list[Mesh]]:
    """(train, held-out validation) meshes: the last ceil(val_fraction * n) are held out."""
    meshes = load_mesh_folder(cfg.meshes, seed=cfg.seed) if cfg.meshes else procedural_meshes(cfg.n_meshes, cfg.seed)
    if len(meshes) < 2:
        raise BopInputError("training needs at least 2 meshes (one is held out for validation)")
    n_val = min(len(meshes) - 1, max(1, math.ceil(cfg.val_fraction * len(meshes))))
    return meshes[:-n_val], meshes[-n_val:]


def _sample_seed(seed: int, step: int, j: int) -> int:
    return (seed * 1_000_003 + step * 1009 + j) % (2**31 - 1)


def _batch(cfg: TrainConfig, meshes: list[Mesh], step: int, device, val: bool = False):
    """Network inputs and targets of one step: A, B (M, 6, S, S); R, t (centred frame), R_gt, t_gt
    (M, ...) and D (M,), M = objects * hypotheses (groups contiguous)."""
    n_obj = cfg.n_val if val else cfg.objects_per_step
    z_min = Z_MIN_REFINE_MM if cfg.kind == "refine" else Z_MIN_SCORE_MM
    out = {k: [] for k in ("A", "B", "R", "t", "R_gt", "t_gt", "D")}
    for j in range(n_obj):
        s_seed = _sample_seed(cfg.seed + (7777 if val else 0), -1 if val else step, j)
        mesh = meshes[(j if val else s_seed) % len(meshes)]
        if cfg.kind == "score":
            # a spread of errors per group: from near-perfect to the full perturbation
            L = cfg.hyp_per_object
            s = make_sample(mesh, L, s_seed, cfg.synth)
            g = torch.Generator().manual_seed(s_seed)
            scale = torch.linspace(0.05, 1.0, L)[torch.randperm(L, generator=g)]
            w = so3_log(s.R @ s.R_gt.T[None].expand(L, 3, 3))
            R = so3_exp(w * scale[:, None]) @ s.R_gt
            t = s.t_gt + (s.t - s.t_gt) * scale[:, None]
        else:
            s = make_sample(mesh, cfg.hyp_per_object, s_seed, cfg.synth)
            R, t = s.R, s.t
        c = s.center_obj
        pts = (s.points_obj - c).to(device)
        tc = to_centered(R, t, c)
        tgc = to_centered(s.R_gt[None], s.t_gt[None], c).expand_as(tc)
        with torch.no_grad():
            A, B = make_pair_inputs(
                pts,
                s.colors.to(device),
                s.rgb.to(device),
                s.xyz.to(device),
                s.K.to(device),
                s.size_mm,
                R.to(device),
                tc.to(device),
                crop_ratio=cfg.crop_ratio,
                z_min_mm=z_min,
                out_size=cfg.crop_size,
            )
        out["A"].append(A)
        out["B"].append(B)
        out["R"].append(R)
        out["t"].append(tc)
        out["R_gt"].append(s.R_gt[None].expand_as(R))
        out["t_gt"].append(tgc)
        out["D"].append(torch.full((R.shape[0],), s.size_mm))
    return {k: torch.cat(v).to(device) for k, v in out.items()}


def _loss(net, cfg: TrainConfig, b) -> torch.Tensor:
    if cfg.kind == "refine":
        out = net(b["A"], b["B"])
        return refine_loss(out["trans"], out["rot"], b["R"], b["t"], b["R_gt"], b["t_gt"], b["D"])
    L = cfg.hyp_per_object
    logits = net(b["A"], b["B"], L)["score_logit"]  # (G, L)
    E = pose_energy(b["R"], b["t"], b["R_gt"], b["t_gt"], b["D"]).reshape(-1, L)
    return conf_loss(logits, E, cfg.sigma)


def _plot(history: list[dict], path: Path, title: str) -> None:
    import matplotlib  # lazy: heavy, and the backend must be chosen before pyplot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    st = [h["step"] for h in history if "train_loss" in h]
    ax.plot(st, [h["train_loss"] for h in history if "train_loss" in h], label="train (per step)", alpha=0.6)
    vs = [h for h in history if h.get("val_loss") is not None]
    if vs:
        ax.plot([h["step"] for h in vs], [h["val_loss"] for h in vs], "o-", label="held-out validation")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def train(cfg: TrainConfig, resume: bool = False, log=print) -> dict:
    """Train (or continue with ``resume``) and return {"run_dir", "history", "best_val", "step"}."""
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    device = torch.device(cfg.device)
    train_meshes, val_meshes = split_meshes(cfg)
    torch.manual_seed(cfg.seed)  # deterministic initial weights
    if cfg.kind == "refine":
        drop = cfg.dropout if cfg.dropout is not None else (0.1 if cfg.width == 1.0 else 0.0)
        net = RefineNet(width=cfg.width, dropout=drop).to(device)
        # zero-initialised output layers: an untrained refiner leaves the poses unchanged (loss = the
        # starting perturbation), so whatever it learns is an improvement over "do nothing"
        for head in (net.trans_head, net.rot_head):
            torch.nn.init.zeros_(head[1].weight)
            torch.nn.init.zeros_(head[1].bias)
    else:
        net = ScoreNet(width=cfg.width).to(device)
    if cfg.crop_size != 160:
        if cfg.width == 1.0 or cfg.crop_size % 8 or not 8 <= cfg.crop_size <= 160:
            raise BopInputError("crop_size: the full layout needs 160; small variants a multiple of 8 in 8..160")
        net.crop_size = int(cfg.crop_size)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    run = cfg.run_dir
    run.mkdir(parents=True, exist_ok=True)
    last = run / "model_last.pth"
    history: list[dict] = []
    start, best_val = 0, float("inf")
    if resume and last.is_file():
        ck = torch.load(last, map_location=device, weights_only=True)
        if ck.get("kind") != cfg.kind or float(ck.get("width", 1.0)) != float(cfg.width):
            raise BopInputError(f"cannot resume: checkpoint is {ck.get('kind')} width {ck.get('width')}", path=last)
        net.load_state_dict(ck["model"], strict=True)
        opt.load_state_dict(ck["optimizer"])
        history = json.loads(ck["history"])
        start, best_val = int(ck["step"]), float(ck.get("best_val", float("inf")))
        log(f"resumed from {last} at step {start}")
    _write_config(cfg, run)
    val_batch = _batch(cfg, val_meshes, 0, device, val=True)
    t0 = time.perf_counter()
    pool_cache: dict = {}
    if start == 0:  # the untrained network's validation loss, the curve's starting point
        history.append({"step": 0, "val_loss": validation_loss(net, cfg, val_batch), "seconds": 0.0})
        log(f"step 0: val {history[-1]['val_loss']:.4f}")
        atomic_write_text(run / "log.jsonl", json.dumps(history[-1]) + "\n")
    for step in range(start + 1, cfg.steps + 1):
        torch.manual_seed(_sample_seed(cfg.seed, step, 99991))
        net.train()
        if cfg.pool:
            key = (step - 1) % cfg.pool + 1
            if key not in pool_cache:
                pool_cache[key] = _batch(cfg, train_meshes, key, device)
            b = pool_cache[key]
        else:
            b = _batch(cfg, train_meshes, step, device)
        loss = _loss(net, cfg, b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        rec = {"step": step, "train_loss": float(loss.detach()), "seconds": round(time.perf_counter() - t0, 2)}
        if step % cfg.val_every == 0 or step == cfg.steps:
            rec["val_loss"] = validation_loss(net, cfg, val_batch)
            if rec["val_loss"] < best_val:
                best_val = rec["val_loss"]
                save_checkpoint(run / CHECKPOINT_NAME, net, cfg.kind, step=step, val_loss=best_val)
            log(f"step {step}: train {rec['train_loss']:.4f}  val {rec['val_loss']:.4f}  ({rec['seconds']:.0f} s)")
        history.append(rec)
        with open(run / "log.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        if "val_loss" in rec:  # checkpoint for --resume at every validation
            save_checkpoint(
                last,
                net,
                cfg.kind,
                step=step,
                optimizer=opt.state_dict(),
                history=json.dumps(history),
                best_val=best_val,
            )
    if history:
        _plot(history, run / "learning_curve.png", f"{cfg.kind} (width {cfg.width:g})")
    return {"run_dir": run, "history": history, "best_val": best_val, "step": max(start, cfg.steps)}


@torch.no_grad()
def validation_loss(net, cfg: TrainConfig, val_batch) -> float:
    net.eval()
    return float(_loss(net, cfg, val_batch))


def _write_config(cfg: TrainConfig, run: Path) -> None:
    d = asdict(cfg)
    d.update(
        {
            "c_in": 6,
            "use_BN": True,
            "normalize_xyz": True,
            "rot_rep": "axis_angle",
            "rot_normalizer_deg": 20.0,
            "input_resize": [160, 160],
            "trans_normalizer": "D/2",
        }
    )
    atomic_write_text(run / "config.yml", yaml.safe_dump(d, sort_keys=False))


@torch.no_grad()
def evaluate_refiner(
    net,
    meshes: list[Mesh],
    n_samples: int,
    seed: int,
    iterations: int = 3,
    hyp_per_object: int = 4,
    synth: SynthConfig = SynthConfig(),
    device="cpu",
) -> dict:
    """Pose error of held-out synthetic hypotheses before and after each of ``iterations`` refinement
    iterations. Returns {"rot_deg": (iterations+1, M), "trans_mm": (...), "trans_frac_D": (...)}
    (row 0 = the starting perturbation)."""
    ref = LearnedRefiner(net.eval(), iterations=1, amp=None)
    rot, tra, frac = [], [], []
    for j in range(n_samples):
        s = make_sample(meshes[j % len(meshes)], hyp_per_object, _sample_seed(seed + 31337, -2, j), synth)
        R, t = s.R.to(device), s.t.to(device)
        rows_r, rows_t = [], []
        for it in range(iterations + 1):
            er, et = pose_errors(R.cpu(), t.cpu(), s.R_gt, s.t_gt)
            rows_r.append(er)
            rows_t.append(et)
            if it < iterations:
                R, t = ref.refine_arrays(
                    points_obj=s.points_obj,
                    colors=s.colors,
                    rgb=s.rgb,
                    xyz_map=s.xyz,
                    K=s.K,
                    diameter_mm=s.size_mm,
                    R=R,
                    t=t,
                    center_obj=s.center_obj,
                )
        rot.append(torch.stack(rows_r))
        tra.append(torch.stack(rows_t))
        frac.append(torch.stack(rows_t) / s.mesh_diameter_mm)
    return {"rot_deg": torch.cat(rot, 1), "trans_mm": torch.cat(tra, 1), "trans_frac_D": torch.cat(frac, 1)}


@torch.no_grad()
def evaluate_icp(
    meshes: list[Mesh],
    n_samples: int,
    seed: int,
    hyp_per_object: int = 4,
    synth: SynthConfig = SynthConfig(),
    config=None,
) -> dict:
    """The training-free refiner (refine/icp.py) on the same held-out samples as :func:`evaluate_refiner`:
    {"rot_deg": (2, M), "trans_mm": (2, M)} (start, after its full schedule)."""
    config = config or PipelineConfig(device="cpu")
    icp = ICPRefiner(config)
    rot, tra = [], []
    for j in range(n_samples):
        s = make_sample(meshes[j % len(meshes)], hyp_per_object, _sample_seed(seed + 31337, -2, j), synth)
        ctx = build_context(s.reference, s.rgb, s.depth_mm, s.K, s.mask, config=config, device="cpu")
        R, t = icp.refine(ctx, s.R, s.t)
        e0 = pose_errors(s.R, s.t, s.R_gt, s.t_gt)
        e1 = pose_errors(R, t, s.R_gt, s.t_gt)
        rot.append(torch.stack([e0[0], e1[0]]))
        tra.append(torch.stack([e0[1], e1[1]]))
    return {"rot_deg": torch.cat(rot, 1), "trans_mm": torch.cat(tra, 1)}


def _summ(x: torch.Tensor) -> dict:
    return {"median": round(float(x.median()), 3), "mean": round(float(x.mean()), 3)}


def evaluate_and_plot(
    weights,
    out_dir="results/training",
    meshes=None,
    n_meshes: int = 24,
    seed: int = 0,
    n_samples: int = 16,
    iterations: int = 3,
    device="cpu",
    hyp_per_object: int = 4,
    with_icp: bool = True,
) -> dict:
    """Held-out evaluation of a trained refiner (the validation meshes of a run with the same
    ``meshes`` / ``n_meshes`` / ``seed``): median/mean rotation (deg) and translation (mm) error at the
    start and after each iteration, the fraction of hypotheses whose error dropped, and the
    training-free ICP refiner on the same hypotheses. Writes refine_eval.json and refine_eval.png."""
    import matplotlib  # lazy: heavy, and the backend must be chosen before pyplot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    net = load_network("refine", weights, device=device)
    cfg = TrainConfig(meshes=meshes, n_meshes=n_meshes, seed=seed)
    _, val_meshes = split_meshes(cfg)
    ev = evaluate_refiner(net, val_meshes, n_samples, seed, iterations, hyp_per_object, cfg.synth, device)
    summary = {
        "checkpoint": str(resolve_checkpoint("refine", weights)),
        "width": float(getattr(net, "width", 1.0)),
        "held_out_meshes": [m.name for m in val_meshes],
        "n_hypotheses": int(ev["rot_deg"].shape[1]),
        "iterations": iterations,
        "rot_deg": [_summ(r) for r in ev["rot_deg"]],
        "trans_mm": [_summ(r) for r in ev["trans_mm"]],
        "add_proxy_frac_D": [_summ(r) for r in ev["trans_frac_D"]],
        "improved_rot_frac": round(float((ev["rot_deg"][-1] < ev["rot_deg"][0]).float().mean()), 3),
        "improved_trans_frac": round(float((ev["trans_mm"][-1] < ev["trans_mm"][0]).float().mean()), 3),
    }
    icp = None
    if with_icp:
        try:
            icp = evaluate_icp(val_meshes, n_samples, seed, hyp_per_object, cfg.synth)
            summary["icp"] = {
                "rot_deg": [_summ(r) for r in icp["rot_deg"]],
                "trans_mm": [_summ(r) for r in icp["trans_mm"]],
            }
        except (ImportError, NotImplementedError, AttributeError) as e:  # ICP not available
            summary["icp"] = f"not measured ({type(e).__name__}: {e})"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "refine_eval.json", summary)
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6))
    its = list(range(iterations + 1))
    for ax, key, lab in ((axs[0], "rot_deg", "rotation error (deg)"), (axs[1], "trans_mm", "translation error (mm)")):
        x = ev[key]
        q1, med, q3 = x.quantile(0.25, dim=1), x.median(dim=1).values, x.quantile(0.75, dim=1)
        ax.fill_between(its, q1, q3, alpha=0.25)
        ax.plot(its, med, "o-", label=f"learned (w {summary['width']:g}), median + IQR")
        if icp is not None:
            ax.plot(
                [0, iterations],
                icp[key].median(dim=1).values,
                "s--",
                label="training-free ICP (start, after its own schedule), median",
            )
        ax.set_xlabel("refinement iteration (0 = start)")
        ax.set_ylabel(lab)
        ax.set_xticks(its)
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    fig.suptitle(f"held-out synthetic set: {summary['n_hypotheses']} hypotheses on {len(val_meshes)} unseen meshes")
    fig.tight_layout()
    with atomic_path(out / "refine_eval.png", suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return summary
