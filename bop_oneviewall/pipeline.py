"""The OneViewAll pipeline: hypotheses -> projection -> refinement -> scoring -> best pose, and a
tracking call that refines a single hypothesis from the previous pose.

Usage on your own arrays (no BOP files needed)::

    from bop_oneviewall.reference import Reference
    from bop_oneviewall.pipeline import OneViewAll
    from bop_oneviewall.config import PipelineConfig

    ref = Reference.from_rgbd(rgb_r, depth_r_mm, mask_r, K_r, R_r, t_r_mm)
    est = OneViewAll(PipelineConfig(mode="standard")).estimate(ref, rgb, depth_mm, K, mask)
    est.R, est.t  # object-to-camera, mm
    est2 = OneViewAll().track(ref, rgb2, depth2_mm, K, est.R, est.t)

Units: mm everywhere; poses object(reference frame)-to-camera.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from .config import PipelineConfig, default_device
from .context import QueryContext, build_context, stack_contexts
from .errors import BopInputError
from .geometry import ArrayLike, DeviceLike, as_tensor
from .hypotheses import guess_translation, mode_hypotheses
from .masks import predicted_mask
from .observation import QueryDetection, QueryFrame, check_detections
from .projection import splat, transform_points
from .reference import Reference
from .refine import Refiner, make_refiner
from .score import Scorer, make_scorer
from .shapes import check_shape


@dataclass
class PoseEstimate:
    """R (3, 3) and t (3,) mm (numpy float64, object-to-camera), score (higher = better),
    timings {"projection", "refinement", "scoring"} in seconds ("projection" = hypothesis
    generation and context building; "scoring" includes the polish of the best few), n_hypotheses,
    and optionally all refined hypotheses (R_all (N,3,3), t_all (N,3), scores_all (N,)) when ``keep_all``."""

    R: np.ndarray
    t: np.ndarray
    score: float
    timings: dict = field(default_factory=dict)
    n_hypotheses: int = 0
    R_all: Optional[np.ndarray] = None
    t_all: Optional[np.ndarray] = None
    scores_all: Optional[np.ndarray] = None
    #: the selection gate g in (0, 1) and its terms (score/evidence.py) when ``config.selection`` is
    #: "evidence", else None: the CSV score is then det_score ** 3 * g (bop_toolkit_adapter/run/scoring.py)
    gate: Optional[float] = None
    evidence: Optional[dict] = None

    @property
    def time(self) -> float:
        return float(sum(self.timings.values()))


def _sync(device):
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


#: how far a stacked pass of several detections (:meth:`OneViewAll.estimate_many`) may differ from one
#: :meth:`OneViewAll.estimate` call per detection: (R abs, t abs in mm, score relative to max(1, |score|)).
#: The stacked tensors take other float32 reduction paths (vector width, loop tails), so the last bits
#: may differ (measured on an AMD EPYC, AVX2: 2e-6 in R, 9e-5 mm in t); a different hypothesis chosen
#: would differ by degrees and millimetres.
STACKED_TOLERANCE = (1e-5, 1e-3, 1e-5)


class OneViewAll:
    """The method. ``refiner`` / ``scorer`` override the ones named in the config (anything
    following the Refiner / Scorer protocols, refine/base.py and score/base.py).

    :meth:`estimate`, :meth:`estimate_many` and :meth:`track` run under ``torch.inference_mode``
    (no autograd bookkeeping: the same numbers as ``torch.no_grad``, and on the CPU, where the
    refinement is bound by the cost of each small torch call, 4-8 % less time per detection in
    standard mode and 7-10 % in lightweight: benchmarks/bench_grad_mode.py, results/bench_grad_mode.md).
    They return numpy arrays; the tensors made on the way (the query context and its caches) are
    inference tensors, except the caches kept beyond the call, which stay normal tensors.

    Example (a reference and a query of the same plate; lightweight: 14 hypotheses):
        >>> import numpy as np
        >>> from bop_oneviewall.reference import Reference
        >>> K = np.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])
        >>> depth = np.zeros((64, 64), np.float32); depth[20:45, 20:45] = 500.0
        >>> rgb = np.full((64, 64, 3), 128, np.uint8)
        >>> ref = Reference.from_rgbd(rgb, depth, depth > 0, K, np.eye(3), [0.0, 0.0, 500.0])
        >>> est = OneViewAll(PipelineConfig(mode="lightweight", device="cpu")).estimate(ref, rgb, depth, K, depth > 0)
        >>> est.n_hypotheses, est.R.shape, bool(abs(np.linalg.det(est.R) - 1) < 1e-5)
        (14, (3, 3), True)
        >>> bool(abs(est.t[2] - 500.0) < 5.0)  # the plate's distance (mm)
        True
    """

    def __init__(
        self, config: PipelineConfig | None = None, refiner: Refiner | None = None, scorer: Scorer | None = None
    ):
        self.config = config or PipelineConfig()
        self.refiner = refiner if refiner is not None else make_refiner(self.config)
        self.scorer = scorer if scorer is not None else make_scorer(self.config)
        self._rot_cache = {}

    @property
    def device(self) -> torch.device:
        return default_device(self.config.device)

    @property
    def detections_per_pass(self) -> int:
        """Detections whose hypotheses :meth:`estimate_many` stacks into one refiner / scorer pass:
        ``config.max_batch_detections``, None = 8 on CUDA, 1 on the CPU."""
        return int(self.config.max_batch_detections or (8 if self.device.type == "cuda" else 1))

    def hypotheses(self, device: DeviceLike = None) -> torch.Tensor:
        """The mode's rotation hypotheses (N, 3, 3), cached per device (a normal tensor, also when
        first asked for inside :meth:`estimate`'s inference mode)."""
        cfg = self.config
        key = (cfg.mode, cfg.prune, cfg.upright_tau, str(device))
        if key not in self._rot_cache:
            with torch.inference_mode(False):
                self._rot_cache[key] = mode_hypotheses(cfg.mode, cfg.prune, tau=cfg.upright_tau).to(device)
        return self._rot_cache[key]

    def context(
        self,
        reference: Reference,
        rgb: ArrayLike,
        depth_mm: ArrayLike,
        K: ArrayLike,
        mask: ArrayLike,
        bbox: Optional[tuple] = None,
    ) -> QueryContext:
        return build_context(reference, rgb, depth_mm, K, mask, bbox=bbox, config=self.config, device=self.device)

    def initial_poses(self, ctx: QueryContext) -> tuple[torch.Tensor, torch.Tensor]:
        """(R (N,3,3), t (N,3) mm): the lattice rotations with the shared translation guess; t
        places the reference points' box centre (object frame) at the guessed 3-D centre."""
        R = self.hypotheses(ctx.device)
        radius = self.config.depth_radius_correction * ctx.size_mm / 2
        c = guess_translation(ctx.depth_mm, ctx.mask, ctx.K, radius_mm=radius)
        t = c[None] - (R @ ctx.reference.center_obj.to(R.dtype))
        return R, t

    def _has_stage(self, *stages: str) -> bool:
        return all(s in self.refiner.stages for s in stages)

    def refine(self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine all hypotheses. A refiner with the stages "coarse" and "fine" (the ICP) runs its
        coarse stage on all N, the scorer (at ``coarse_size`` px, ``coarse_points`` points) keeps
        max(keep_min, ceil(keep_frac N)), and the fine stage refines those; a refiner without
        stages (the learned one) refines all N in one call. A stacked context (``ctx.groups``):
        N per detection, kept per detection.

        Early stopping (a refiner with ``refine_early``, the ICP): after ``coarse_early_steps``
        coarse steps only the max(2 kept, ceil(coarse_early_keep_frac N)) hypotheses that fit best
        go on to the end of the coarse stage and the scorer's cut (when that stops at least half of
        them: standard 240 -> 96, lightweight none); after ``fine_early_steps`` fine
        steps only the max(polish_k, fine_early_keep) best (0 steps: no early stop)."""
        cfg = self.config
        if not self._has_stage("coarse", "fine"):
            return self.refiner.refine(ctx, R, t)
        n_per = R.shape[0] // (ctx.groups or 1)
        n_keep = max(cfg.keep_min, int(np.ceil(cfg.keep_frac * n_per)))
        early = getattr(self.refiner, "refine_early", None)
        if early is None:  # a staged refiner without early stopping
            R, t = self.refiner.refine(ctx, R, t, stage="coarse")
        else:
            # at least twice the kept count: the scorer still makes the cut among the ones that went on
            n_early = max(2 * n_keep, int(np.ceil(cfg.coarse_early_keep_frac * n_per)))
            # only where it stops at least half (lightweight: 14 -> 12 would save nothing worth a ranking change)
            on = cfg.coarse_early_steps and 2 * n_early <= n_per
            R, t, _ = early(ctx, R, t, "coarse", (cfg.coarse_early_steps, n_early) if on else None)
        if n_keep < R.shape[0] // (ctx.groups or 1):
            s = self.scorer.score(ctx, R, t, size=cfg.coarse_size, n_points=cfg.coarse_points)
            keep = _top(ctx, s, n_keep, sort=True)
            R, t = R[keep], t[keep]
        if early is None:
            return self.refiner.refine(ctx, R, t, stage="fine")
        n_fine = max(cfg.polish_k, cfg.fine_early_keep)
        R, t, _ = early(ctx, R, t, "fine", (cfg.fine_early_steps, n_fine) if cfg.fine_early_steps else None)
        return R, t

    @torch.inference_mode()
    def estimate(
        self,
        reference: Reference,
        rgb: ArrayLike,
        depth_mm: ArrayLike,
        K: ArrayLike,
        mask: ArrayLike,
        bbox: Optional[tuple] = None,
        keep_all: bool = False,
    ) -> PoseEstimate:
        """Pose of the reference's object in a query frame.

        rgb (H, W, 3) uint8, depth_mm (H, W) mm (0 = invalid), K (3, 3), mask (H, W) bool (the
        detection), bbox (x, y, w, h) optional (default: the mask's box). Raises BopInputError
        when the mask is empty or has no valid depth (the BOP runner reports and skips).
        """
        t0 = time.perf_counter()
        ctx = self.context(reference, rgb, depth_mm, K, mask, bbox)
        R, t = self.initial_poses(ctx)
        return self._solve(ctx, R, t, t0, keep_all)[0]

    @torch.inference_mode()
    def estimate_many(
        self,
        reference: Reference,
        rgb: ArrayLike,
        depth_mm: ArrayLike,
        K: ArrayLike,
        masks,
        bboxes=None,
    ) -> list[PoseEstimate]:
        """Poses of several detections of the reference's object in one query frame (the top-K
        detections of an object, or every detection of it in the 6D detection task): the
        hypotheses of all of them go through the same batched refiner and scorer calls (a stacked
        QueryContext; ``config.max_batch_detections`` detections per pass, by default 8 on CUDA and
        1 on the CPU, where one pass per detection is faster). One PoseEstimate per
        mask, in order; each is what :meth:`estimate` gives for that detection alone, to float
        rounding of the batched kernels (:data:`STACKED_TOLERANCE`; bit for bit with one detection
        per pass). ``timings``: the pass's, split evenly over its detections.

        masks: sequence of (H, W) bool; bboxes: sequence of (x, y, w, h) or None (each: the mask's
        box). Raises BopInputError as :meth:`estimate` does for any of them.
        """
        masks = list(masks)
        bboxes = list(bboxes) if bboxes is not None else [None] * len(masks)
        if len(bboxes) != len(masks):
            raise BopInputError(f"estimate_many: {len(masks)} masks but {len(bboxes)} boxes")
        dev = self.device
        rgb_t = rgb if isinstance(rgb, torch.Tensor) else as_tensor(rgb, dtype=torch.uint8, device=dev)
        depth_t, K_t = as_tensor(depth_mm, device=dev), as_tensor(K, device=dev)  # converted once for all
        out: list[PoseEstimate] = []
        step = self.detections_per_pass
        for i in range(0, len(masks), step):
            t0 = time.perf_counter()
            part = zip(masks[i : i + step], bboxes[i : i + step])
            ctxs = [self.context(reference, rgb_t, depth_t, K_t, m, b) for m, b in part]
            poses = [self.initial_poses(c) for c in ctxs]
            if len(ctxs) == 1:
                out += self._solve(ctxs[0], *poses[0], t0)
                continue
            ctx = stack_contexts(ctxs)
            out += self._solve(ctx, torch.cat([p[0] for p in poses]), torch.cat([p[1] for p in poses]), t0)
        return out

    def estimate_observation(
        self, reference: Reference, frame: QueryFrame, detection: QueryDetection, keep_all: bool = False
    ) -> PoseEstimate:
        """:meth:`estimate` on typed inputs (bop_oneviewall.observation: the frame's rgb, depth_mm and
        K, the detection's mask and bbox); the same PoseEstimate as that call on the same arrays.
        BopInputError when the detection's mask is not of the frame's size."""
        (det,) = check_detections(frame, [detection])
        return self.estimate(reference, frame.rgb, frame.depth_mm, frame.K, det.mask, det.bbox, keep_all)

    def estimate_detections(self, reference: Reference, frame: QueryFrame, detections) -> list[PoseEstimate]:
        """:meth:`estimate_many` on typed inputs: several QueryDetection of the reference's object in
        one QueryFrame, one PoseEstimate each, in order (the same as that call on the same arrays)."""
        dets = check_detections(frame, detections)
        masks, boxes = [d.mask for d in dets], [d.bbox for d in dets]
        return self.estimate_many(reference, frame.rgb, frame.depth_mm, frame.K, masks, boxes)

    def _solve(self, ctx: QueryContext, R, t, t0: float, keep_all: bool = False) -> list[PoseEstimate]:
        """Refine, score, polish and pick the best of the initial hypotheses (R (N,3,3), t (N,3));
        one PoseEstimate per detection of ``ctx`` (a stacked context: N / G per detection)."""
        dev = self.device
        G = ctx.groups or 1
        n_hyp = int(R.shape[0]) // G
        _sync(dev)
        t1 = time.perf_counter()
        if self.config.refine:
            R, t = self.refine(ctx, R, t)
        _sync(dev)
        t2 = time.perf_counter()
        s = self.scorer.score(ctx, R, t)
        if self.config.refine and self._has_stage("polish") and self.config.polish_k > 0:
            # polish the best few (of each detection) and re-score them
            top = _top(ctx, s, min(self.config.polish_k, s.shape[0] // G))
            Rp, tp = self.refiner.refine(ctx, R[top], t[top], stage="polish")
            sp = self.scorer.score(ctx, Rp, tp)
            R, t, s = R.clone(), t.clone(), s.clone()
            R[top], t[top], s[top] = Rp, tp, sp
        if ctx.groups is None:
            best = [int(torch.argmax(s))]
        else:
            n = s.shape[0] // G
            best = (s.reshape(G, n).argmax(1) + torch.arange(G, device=s.device) * n).tolist()
        if self.config.mask_refit and self.config.refine:
            members = [ctx] if ctx.groups is None else ctx.extras["members"]
            R, t, s = R.clone(), t.clone(), s.clone()  # once for all detections (not per accepted refit)
            for j, b in enumerate(best):
                Rj, tj = self._refit(members[j], R[b : b + 1], t[b : b + 1])
                if Rj is not None:
                    R[b], t[b] = Rj[0], tj[0]
                    s[b] = self.scorer.score(members[j], Rj, tj)[0]
        gates, terms = self._evidence(ctx, R[best], t[best], s[best])
        _sync(dev)
        t3 = time.perf_counter()
        timings = {"projection": (t1 - t0) / G, "refinement": (t2 - t1) / G, "scoring": (t3 - t2) / G}
        Rb, tb, sb = R[best].double().cpu().numpy(), t[best].double().cpu().numpy(), s[best].cpu()
        out = [
            PoseEstimate(
                R=Rb[j],
                t=tb[j],
                score=float(sb[j]),
                timings=dict(timings),
                n_hypotheses=n_hyp,
                gate=None if gates is None else float(gates[j]),
                evidence=None if terms is None else {k: float(v[j]) for k, v in terms.items()},
            )
            for j in range(len(best))
        ]
        if keep_all and ctx.groups is None:
            out[0].R_all, out[0].t_all, out[0].scores_all = R.cpu().numpy(), t.cpu().numpy(), s.cpu().numpy()
        return out

    def _refit(self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor):
        """Re-estimate one detection's pose (R (1,3,3), t (1,3) mm) with the mask that pose predicts
        (config.mask_refit): the reference's silhouette at (R, t) in the full image, less the pixels
        whose observed depth lies more than mask_refit_frac * D from the predicted depth (an occluder
        in front, the background behind; pixels without depth stay; masks.predicted_mask). The
        refiner's ``mask_refit_stage`` (or its whole refinement) runs from (R, t) against that
        mask; (R', t') is returned when it scores better than (R, t) against the same mask, else
        (None, None) (also when the predicted mask keeps under a quarter of the detection's pixels
        with depth, or is empty)."""
        cfg = self.config
        zq = ctx.depth_mm
        m2 = predicted_mask(
            transform_points(ctx.points_obj, R, t)[0],
            ctx.K,
            zq,
            cfg.mask_refit_frac * ctx.size_mm,
            kernel_lambda=cfg.splat_lambda,
            near_mm=cfg.splat_near_mm,
        )
        n_depth = int((m2 & (zq > 0)).sum())
        if n_depth < 0.25 * int((ctx.mask & (zq > 0)).sum()) or n_depth < cfg.icp_min_pairs:
            return None, None
        ctx2 = build_context(ctx.reference, ctx.rgb, zq, ctx.K, m2, config=cfg, device=zq.device, xyz=ctx.xyz)
        if self._has_stage(cfg.mask_refit_stage):
            R2, t2 = self.refiner.refine(ctx2, R, t, stage=cfg.mask_refit_stage)
        else:
            R2, t2 = self.refiner.refine(ctx2, R, t)
        s2 = self.scorer.score(ctx2, torch.cat([R, R2]), torch.cat([t, t2]))
        return (R2, t2) if bool(s2[1] > s2[0]) else (None, None)

    def _evidence(self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor):
        """(gate (G,), terms {name: (G,)}) of the chosen pose of each detection when
        ``config.selection`` is "evidence" (score/evidence.py), else (None, None)."""
        if self.config.selection != "evidence":
            return None, None
        from .score.evidence import EVIDENCE_TERMS, evidence_gate, evidence_terms

        terms = evidence_terms(ctx, R, t)
        gate = evidence_gate(terms, s, self.config).cpu()
        return gate, {k: terms[k].cpu() for k in EVIDENCE_TERMS}

    @torch.inference_mode()
    def track(
        self,
        reference: Reference,
        rgb: ArrayLike,
        depth_mm: ArrayLike,
        K: ArrayLike,
        R_prev: ArrayLike,
        t_prev: ArrayLike,
        mask: Optional[ArrayLike] = None,
    ) -> PoseEstimate:
        """Refine a single hypothesis, the previous pose (R_prev (3,3), t_prev (3,) mm), on a new
        frame (the paper's tracking use). Without ``mask`` the region is the projection of the
        reference at the previous pose (dilated by the crop margin)."""
        dev = self.device
        t0 = time.perf_counter()
        Rp, tp = as_tensor(R_prev, device=dev), as_tensor(t_prev, device=dev)
        check_shape(Rp, ("3 3", "1 3 3", "9"), "R_prev")
        check_shape(tp, ("3", "1 3", "3 1"), "t_prev")
        Rp, tp = Rp.reshape(1, 3, 3), tp.reshape(1, 3)
        depth = as_tensor(depth_mm, device=dev)
        check_shape(depth, "H W", "depth_mm")
        K_t = as_tensor(K, device=dev)
        check_shape(K_t, ("3 3", "9"), "K")
        K_t = K_t.reshape(3, 3)
        if mask is None:
            mask = self._projected_mask(reference, Rp, tp, K_t, depth)
        ctx = self.context(reference, rgb, depth, K_t, mask)
        _sync(dev)
        t1 = time.perf_counter()
        if not self.config.refine:
            R, t = Rp, tp
        elif self._has_stage("track"):
            R, t = self.refiner.refine(ctx, Rp, tp, stage="track")
        else:
            R, t = self.refiner.refine(ctx, Rp, tp)
        _sync(dev)
        t2 = time.perf_counter()
        s = self.scorer.score(ctx, R, t)
        _sync(dev)
        t3 = time.perf_counter()
        return PoseEstimate(
            R=R[0].double().cpu().numpy(),
            t=t[0].double().cpu().numpy(),
            score=float(s[0]),
            timings={"projection": t1 - t0, "refinement": t2 - t1, "scoring": t3 - t2},
            n_hypotheses=1,
        )

    def _projected_mask(self, reference, R, t, K, depth) -> torch.Tensor:
        """(H, W) bool: the silhouette of the reference points at pose (R, t) in the full image."""
        H, W = depth.shape
        ref = reference.to(depth.device)
        pts, _, _ = ref.fused(self.config.mirror_fusion)
        cfg = self.config
        out = splat(
            transform_points(pts, R, t), None, K, H, W, kernel_lambda=cfg.splat_lambda, near_mm=cfg.splat_near_mm
        )
        m = out.valid[0]
        if not bool(m.any()):
            raise BopInputError("tracking: the previous pose projects outside the image")
        return m


def _top(ctx: QueryContext, s: torch.Tensor, k: int, sort: bool = False) -> torch.Tensor:
    """Indices of the ``k`` best scores ``s`` (N,): of all N for one detection, of each detection's
    N / G for a stacked context (detection-major, so the kept set is laid out as before).
    ``sort``: in index order (within each detection)."""
    if ctx.groups is None:
        top = torch.topk(s, k).indices
        return top.sort().values if sort else top
    G = ctx.groups
    n = s.shape[0] // G
    top = torch.topk(s.reshape(G, n), k, dim=1).indices
    if sort:
        top = top.sort(1).values
    return (top + torch.arange(G, device=s.device)[:, None] * n).reshape(-1)
