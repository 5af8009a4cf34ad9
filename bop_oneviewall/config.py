"""Typed configuration of the OneViewAll pipeline: the modes table (as data) and every constant
of the method in one place.

Units: millimetres for lengths, degrees for angles, pixels for image sizes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import torch

from .errors import BopInputError


@dataclass(frozen=True)
class ModeSpec:
    """One row of the paper's pose-initialisation table.

    n_sphere: Fibonacci view directions; dphi_deg: in-plane rotation step (degrees);
    n_max = n_sphere * 360 / dphi_deg; n_upright: count after upright pruning, as printed in the
    paper and as this code's lattice gives it (None: the mode does not prune);
    upright_pruning: whether the mode prunes by default.
    """

    name: str
    n_sphere: int
    dphi_deg: float
    n_max: int
    n_upright: Optional[int]
    upright_pruning: bool


MODES: dict[str, ModeSpec] = {
    m.name: m
    for m in (
        ModeSpec("lightweight", 20, 180.0, 40, 14, True),
        # The paper's standard mode "can be used with or without height pruning"; for datasets
        # other than LINEMOD it is used without (paper Sec. 4), so pruning is off by default here.
        ModeSpec("standard", 60, 90.0, 240, 80, False),
        ModeSpec("full", 60, 90.0, 240, None, False),
    )
}

#: Upright pruning threshold on the camera's object-frame height (unit sphere).
UPRIGHT_TAU = 0.35
#: Splat kernel K(du, dv) in mm, indexed [dv + 1][du + 1] (paper: metres * 1000).
SPLAT_KERNEL_MM = ((2.0, 1.0, 2.0), (1.0, 0.0, 1.0), (2.0, 1.0, 2.0))
#: E = z + lambda * K.
SPLAT_LAMBDA = 1.0
#: Symmetry self-check: minimal distortion / size above which mirror fusion is off.
SELF_CHECK_THRESHOLD = 0.3
#: Candidate mirror planes (object frame): the coordinate that is negated.
MIRROR_PLANES = ("x", "y", "z")


def default_device(device: torch.device | str | None = None) -> torch.device:
    """``device`` as a torch.device; None / "" = CUDA when available, else CPU.

    Example:
        >>> default_device("cpu")
        device(type='cpu')
    """
    if device:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def config_value(config, value, field_name: str):
    """``value`` if given (not None), else ``config.<field_name>``: how the refiners and scorers let a
    constructor argument override a PipelineConfig field.

    Example:
        >>> config_value(PipelineConfig(), None, "icp_min_pairs"), config_value(PipelineConfig(), 5, "icp_min_pairs")
        (12, 5)
    """
    return getattr(config, field_name) if value is None else value


REFINERS = ("icp", "learned")
SCORERS = ("geometric", "learned")
MIRROR_FUSION = ("auto", "on", "off")
#: how the CSV score rates an estimate among its object's detections (PipelineConfig.selection)
SELECTIONS = ("geometric", "evidence")


@dataclass
class PipelineConfig:
    """Everything the pipeline needs to know; defaults are the training-free method.

    mode: lightweight | standard | full (see :data:`MODES`).
    refine: False = score the unrefined hypotheses (no refinement with any refiner).
    iterations: network update iterations K of the learned refiner (paper: 3); only the learned
        refiner reads it. The ICP's schedule is its own: ``coarse_steps`` on all hypotheses,
        ``fine_steps`` on the kept ones, ``polish_steps`` on the best ``polish_k``.
    refiner: "icp" (training-free, default) or "learned" (networks, needs ``weights_dir``).
    scorer: "geometric" (training-free, default) or "learned".
    mirror_fusion: "auto" (symmetry self-check decides), "on" (use the best plane even if the
        check fails), "off".
    upright_pruning: None = the mode's default; True / False to force.
    device: torch device string or None (= CUDA when available, else CPU).
    seed: seeds every random choice (point subsampling).
    weights_dir: folder with the learned networks' weights.

    Every other field is a constant of the training-free method (units in the names: ``_mm``,
    ``_px``, ``_deg``, ``_frac`` = a fraction of the object size D), so that
    ``dataclasses.asdict(config)`` is the complete record of a run's method settings.

    Example:
        >>> cfg = PipelineConfig(mode="lightweight")
        >>> cfg.mode_spec.n_max, cfg.prune, cfg.score_w_color
        (40, True, 0.3)
        >>> import dataclasses
        >>> dataclasses.asdict(cfg)["icp_min_pairs"]
        12
    """

    mode: str = "standard"
    refine: bool = True
    iterations: int = 3
    refiner: str = "icp"
    scorer: str = "geometric"
    mirror_fusion: str = "auto"
    upright_pruning: Optional[bool] = None
    device: Optional[str] = None
    seed: int = 0
    weights_dir: Optional[str] = None

    # --- training-free internals (mm, px) ---
    #: number of reference points kept (random subsample, seeded) for projection.
    max_reference_points: int = 2500
    #: side (px) of the square working crop around the detection (fine ICP, scoring).
    work_size: int = 96
    #: crop side = crop_scale * max(bbox w, h).
    crop_scale: float = 1.3
    #: coarse stage (all hypotheses): crop side px, reference points, Gauss-Newton steps, and the
    #: trimming radius schedule (fractions of the object size D, first -> last step).
    coarse_size: int = 48
    coarse_points: int = 500
    coarse_steps: int = 5
    coarse_radius: tuple = (0.4, 0.1)
    #: hypotheses kept after the coarse stage: max(keep_min, ceil(N * keep_frac)).
    keep_frac: float = 0.125
    keep_min: int = 6
    #: early stopping (refine/icp.py ICPRefiner._run): after ``coarse_early_steps`` of the coarse
    #: steps (0 = never) only the max(2 kept, ceil(N * coarse_early_keep_frac)) hypotheses that fit
    #: best (mean Tukey weight of their visible points) go on, where that is at most N / 2 (standard:
    #: 240 -> 96; lightweight: none); after ``fine_early_steps`` of the fine steps only the
    #: max(polish_k, fine_early_keep) best of each detection.
    coarse_early_steps: int = 2
    coarse_early_keep_frac: float = 0.4
    fine_early_steps: int = 3
    fine_early_keep: int = 10
    #: fine stage (kept hypotheses): steps, points and radius schedule (at work_size).
    fine_steps: int = 6
    fine_points: int = 1500
    fine_radius: tuple = (0.12, 0.03)
    #: polish: the best ``polish_k`` after the fine stage get ``polish_steps`` more steps.
    polish_k: int = 3
    polish_steps: int = 10
    polish_radius: tuple = (0.1, 0.03)
    #: tracking (one hypothesis from the previous pose): fine stage, then this many polish steps.
    track_polish_steps: int = 12
    #: ``estimate_many``: detections of one object in one image whose hypotheses share one batched
    #: refiner / scorer pass (more are done in passes of this many; 1 = one detection per pass).
    #: None = by device: 8 on CUDA (fewer, larger kernels), 1 on the CPU, where the larger tensors
    #: of a stacked pass run slower than one pass per detection (results/bench_topk.md: 0.86x with
    #: 1 thread; 0.92x with ``--threads 2``). The poses are the same either way.
    max_batch_detections: Optional[int] = None
    #: inlier threshold of the scorer's depth residual, as a fraction of D (and at least 5 mm).
    score_inlier_frac: float = 0.05
    #: move the initial translation from the visible surface toward the centre by this fraction
    #: of the estimated radius (D/2) along the viewing ray.
    depth_radius_correction: float = 0.5

    # --- projective ICP (refine/icp.py) ---
    #: weight of the point-to-point rows relative to the point-to-plane rows of Gauss-Newton.
    icp_point_to_point_weight: float = 0.05
    #: a splatted point is visible when within max(icp_visibility_min_mm, icp_visibility_frac * D)
    #: of the z-buffer at its pixel.
    icp_visibility_frac: float = 0.03
    icp_visibility_min_mm: float = 3.0
    #: per-step clamps of the rigid update: rotation angle (deg) and translation (fraction of D).
    icp_max_step_deg: float = 15.0
    icp_max_translation_frac: float = 0.3
    #: association region: the detection mask dilated by this many px (of the stage's crop).
    icp_mask_dilation_px: int = 2
    #: local-search stride (px) of the 3x3 association neighbourhood: (coarse stage, fine/polish).
    icp_search_stride_px: tuple = (1, 2)
    #: the coarse stage uses the local search only in its last this-many steps.
    icp_coarse_search_last_steps: int = 2
    #: Marquardt damping of the 6x6 normal equations: relative to each diagonal entry, plus an
    #: absolute term times (1 + mean diagonal).
    icp_damping_rel: float = 1e-3
    icp_damping_abs: float = 1e-6
    #: a hypothesis with fewer associated pairs than this keeps its pose for that step.
    icp_min_pairs: int = 12

    # --- geometric scorer (score/geometric.py) ---
    #: score = inlier - w_violation * violation - w_outside * outside + w_color * colour * inlier.
    score_w_violation: float = 1.0
    score_w_outside: float = 0.5
    score_w_color: float = 0.3
    #: lower bound (mm) of the inlier threshold tau = max(score_min_inlier_mm, score_inlier_frac * D).
    score_min_inlier_mm: float = 5.0
    #: "outside" counts projected pixels outside the detection mask dilated by this many px.
    score_mask_dilation_px: int = 2

    # --- the detection mask's repair (masks.py: gate_mask) ---
    #: keep the mask's pixels with depth within mask_gate_frac * D of the robust centre of its densest
    #: depth band (0 = the mask as given), but only when that drops at least mask_gate_min_drop of them
    #: (a leak, not a good mask's stray edge pixels). 0.7 keeps 99.4 % (seg-grabcut) / 99.9 %
    #: (hard-cnos) of the object's pixels of the IMAGES20 detections and drops 38 % / 51 % of the leaked
    #: ones (0.6: 99.0 % / 98.8 % and 51 % / 62 %; its AR on IMAGES20 was within 0.3 points of 0.7's, and
    #: lower on 5 of the 6 held-out rows of results/lmo-dev/masks.md); chosen with mask_refit
    mask_gate_frac: float = 0.7
    mask_gate_min_drop: float = 0.1
    #: drop the mask's pixels on the surface the object stands on (masks.support_plane_cut: the
    #: dominant plane around the detection, in a window of mask_plane_window x the box's side, with
    #: the rest of the mask in front of it), within max(mask_plane_min_mm, mask_plane_tol_frac * D),
    #: when that is at least mask_plane_min_cut of the mask's pixels with depth (a leak onto the table,
    #: not a good mask's base band)
    #: (chosen on IMAGES20, results/lmo-dev/masks.md: tolerance 0.02 D / 4 mm over 0.03 / 5 and 0.04 / 6;
    #: min_cut 0.1 over 0.02: on the mild masks half of a smaller cut is the object's own base band)
    mask_plane_cut: bool = True
    mask_plane_tol_frac: float = 0.02
    mask_plane_min_mm: float = 4.0
    mask_plane_window: float = 2.0
    mask_plane_min_cut: float = 0.1
    #: re-estimate with the mask the pose predicts (pipeline.OneViewAll._refit): after the best pose
    #: of a detection is chosen, the reference's silhouette at that pose, less the pixels whose depth
    #: differs from the predicted one by more than mask_refit_frac * D (occluders in front, background
    #: behind), becomes the mask of a second refinement from that pose (the refiner's "track" stage);
    #: the refit pose is kept when it scores better against that mask
    mask_refit: bool = True
    mask_refit_frac: float = 0.1
    #: the refiner stage the refit runs (a refiner without it: its whole refinement)
    mask_refit_stage: str = "track"

    #: upright pruning keeps views whose camera height on the unit sphere (object z) is >= this.
    upright_tau: float = UPRIGHT_TAU

    # --- the reference view (reference.py: Reference.from_rgbd(..., config=) reads these) ---
    #: symmetry self-check: mirror fusion is off when the best plane's distortion (units of D/2) exceeds this.
    self_check_threshold: float = SELF_CHECK_THRESHOLD
    #: cleaning: a pixel more than this behind its nearest valid 4-neighbour is a mixed edge pixel (mm).
    reference_edge_jump_mm: float = 15.0
    #: cleaning: points farther from the median point than median + n * 1.4826 MAD are background bleed.
    reference_outlier_n_mad: float = 4.0
    #: fewer clean points than this: the reference is refused.
    reference_min_points: int = 30
    #: size D: points beyond this many standard deviations (per axis) are dropped before the 5-95 % spans.
    reference_size_n_sigma: float = 3.0
    #: query normals: zero across depth jumps larger than this (mm) (context.py).
    normals_max_jump_mm: float = 20.0

    # --- projection (projection.py; the kernel table itself is SPLAT_KERNEL_MM) ---
    #: splat energy E = z + splat_lambda * K(du, dv) (mm); points nearer than splat_near_mm are dropped.
    splat_lambda: float = SPLAT_LAMBDA
    splat_near_mm: float = 1.0

    # --- selection among an object's detections (score/evidence.py, bop_toolkit_adapter/run/scoring.py) ---
    #: "geometric": the CSV score is det_score**3 * clip(pose score); "evidence": det_score**3 * g with
    #: g = sigmoid(evidence_bias + evidence_w_pose * pose score + sum_k evidence_w_k * term_k), the terms
    #: of score/evidence.py at the chosen pose (whole image); weights fitted on LM-O dev images
    #: (results/lmo-dev/selection.md: fit_gate.py --pointwise, g fitted to each estimate's own BOP recall,
    #: on the IMAGES20 hard-cnos and IMAGES10 sim-cnos runs, standard mode; terms with weight 0 are not used).
    selection: str = "evidence"
    evidence_bias: float = -9.5834
    evidence_w_pose: float = 2.6936
    evidence_w_fit: float = 0.0
    evidence_w_free: float = 0.0
    evidence_w_occluded: float = -4.4583
    evidence_w_sil_iou: float = 2.3933
    evidence_w_cover: float = 0.0
    evidence_w_color: float = 8.9446

    def __post_init__(self):
        if self.mode not in MODES:
            raise BopInputError(f"mode: unknown {self.mode!r}; expected one of {sorted(MODES)}")
        if self.refiner not in REFINERS:
            raise BopInputError(f"refiner: unknown {self.refiner!r}; expected one of {REFINERS}")
        if self.scorer not in SCORERS:
            raise BopInputError(f"scorer: unknown {self.scorer!r}; expected one of {SCORERS}")
        if self.max_batch_detections is not None and int(self.max_batch_detections) < 1:
            raise BopInputError(f"max_batch_detections: must be >= 1 or None, got {self.max_batch_detections}")
        if self.mirror_fusion not in MIRROR_FUSION:
            raise BopInputError(f"mirror_fusion: unknown {self.mirror_fusion!r}; expected one of {MIRROR_FUSION}")
        if self.selection not in SELECTIONS:
            raise BopInputError(f"selection: unknown {self.selection!r}; expected one of {SELECTIONS}")
        if not isinstance(self.refine, bool):
            raise BopInputError(f"refine: expected True or False, got {self.refine!r}")
        if self.iterations < 0:
            raise BopInputError(f"iterations: must be >= 0, got {self.iterations}")
        if not isinstance(self.mask_plane_cut, bool):
            raise BopInputError(f"mask_plane_cut: expected True or False, got {self.mask_plane_cut!r}")
        if self.mask_plane_tol_frac < 0 or self.mask_plane_min_mm < 0 or self.mask_plane_window <= 0:
            raise BopInputError(
                "mask_plane_tol_frac, mask_plane_min_mm: must be >= 0 and mask_plane_window > 0, got "
                f"{self.mask_plane_tol_frac}, {self.mask_plane_min_mm}, {self.mask_plane_window}"
            )
        if not 0.0 <= self.mask_plane_min_cut <= 1.0:
            raise BopInputError(f"mask_plane_min_cut: must be in [0, 1], got {self.mask_plane_min_cut}")

    @property
    def mode_spec(self) -> ModeSpec:
        return MODES[self.mode]

    @property
    def prune(self) -> bool:
        """Whether upright pruning is applied (explicit setting, else the mode's default)."""
        return self.mode_spec.upright_pruning if self.upright_pruning is None else self.upright_pruning

    def replace(self, **kw) -> "PipelineConfig":
        """A copy with the given fields changed (validated again)."""
        return replace(self, **kw)


def parse_overrides(items) -> dict:
    """PipelineConfig fields from ``FIELD=VALUE`` strings (the command line's ``--set``): the value
    is read as a Python literal (``0.8``, ``True``, ``(0.4, 0.1)``, ``None``) and must have the
    field's type (an int where a float is expected is accepted); a bare word is a string.
    Raises BopInputError naming the item on an unknown field or a value of the wrong type.

    Example:
        >>> parse_overrides(["keep_frac=0.25", "coarse_radius=(0.5, 0.1)", "mode=lightweight"])
        {'keep_frac': 0.25, 'coarse_radius': (0.5, 0.1), 'mode': 'lightweight'}
    """
    import ast
    import dataclasses

    defaults = {f.name: f.default for f in dataclasses.fields(PipelineConfig)}
    out = {}
    for item in items or ():
        name, sep, text = str(item).partition("=")
        name = name.strip()
        if not sep or not name:
            raise BopInputError(f"--set {item!r}: expected FIELD=VALUE")
        if name not in defaults:
            raise BopInputError(f"--set {item!r}: PipelineConfig has no field {name!r}")
        try:
            value = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            value = text.strip()
        d = defaults[name]
        if isinstance(d, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(d, tuple) and isinstance(value, list):
            value = tuple(value)
        ok = d is None or value is None or type(value) is type(d)
        if not ok:
            raise BopInputError(f"--set {item!r}: {name} expects a {type(d).__name__}, got {value!r}")
        out[name] = value
    return out
