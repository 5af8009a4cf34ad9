"""Learned refiner: the FoundationPose-format RefineNet with the update rule its checkpoint was trained for.

Per iteration (default 3), for all N hypotheses at once (in memory-sized chunks):

1. crops around the projection of each hypothesis' translation (:mod:`bop_oneviewall.crops`);
   A = reference points splatted at the hypothesis with the crop intrinsics, B = query crop;
2. network -> trans (N,3), rot (N,3);
3. update (camera frame, applied on the left):
   dt = trans * D/2 (mm);  w = tanh(rot) * 20 deg (0.349066 rad);  dR = Rodrigues(w)^T;
   t <- t + dt;  R <- dR @ R.

The network sees the object frame centred at ``center_obj`` (the reference points' bounding-box
centre), as FoundationPose centres its meshes; poses are converted in and out, so callers use the
reference's own object frame. On CUDA the network runs under autocast (fp16 by default, bf16 on
request); outputs are cast back to float32 before the update.
"""

from __future__ import annotations

import contextlib
import math
from typing import Iterator, Optional

import torch

from ..config import default_device
from ..crops import CROP_RATIO, CROP_SIZE, Z_MIN_REFINE_MM, make_pair_inputs, query_xyz_map
from ..geometry import as_tensor, so3_exp
from ..shapes import check_poses
from ..weights import load_network

#: rotation normaliser of the checkpoint, radians (20 degrees)
ROT_NORMALIZER_RAD = math.radians(20.0)
#: default refinement iterations (the authors' code and the paper's best)
ITERATIONS = 3
#: memory estimate per hypothesis pair at 160 x 160 during inference, MB (full width); calibrated by
#: benchmarks/bench_gpu.py; fp16/bf16 autocast halves it
PAIR_MEMORY_MB_FP32 = 24.0
#: default memory budget of one network batch, MB (keeps N = 240 well under 6 GB)
MEMORY_BUDGET_MB = 3000.0


def autocast_context(device: torch.device, amp: Optional[str]):
    """torch.autocast on CUDA with 'fp16' | 'bf16'; a no-op on CPU or when amp is None/'off'."""
    if device.type != "cuda" or amp in (None, "off", "fp32", False):
        return contextlib.nullcontext()
    dtype = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(amp)
    if dtype is None:
        raise ValueError(f"amp must be 'fp16', 'bf16' or None, got {amp!r}")
    return torch.autocast("cuda", dtype=dtype)


def batch_size_for(
    n: int,
    device: torch.device,
    amp: Optional[str],
    width: float = 1.0,
    memory_budget_mb: float = MEMORY_BUDGET_MB,
    max_batch: Optional[int] = None,
) -> int:
    """Pairs per network batch: as many as fit ``memory_budget_mb`` (and the free CUDA memory),
    at least 1, at most n. Batching by memory: N = 240 runs in several batches when it must."""
    if max_batch is not None:
        return max(1, min(n, int(max_batch)))
    per = PAIR_MEMORY_MB_FP32 * max(min(width, 1.0), 0.125)  # activations scale ~ with the channels
    if device.type == "cuda" and amp not in (None, "off", "fp32", False):
        per /= 2
    budget = memory_budget_mb
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        budget = min(budget, 0.8 * free / 2**20)
    return max(1, min(n, int(budget // per)))


def chunks(n: int, size: int) -> Iterator[slice]:
    for s in range(0, n, size):
        yield slice(s, min(n, s + size))


def apply_update(
    R: torch.Tensor, t: torch.Tensor, trans: torch.Tensor, rot: torch.Tensor, diameter_mm
) -> tuple[torch.Tensor, torch.Tensor]:
    """The checkpoint's update rule. R (N,3,3), t (N,3) mm, raw outputs trans/rot (N,3):
    t' = t + trans * D/2; R' = Rodrigues(tanh(rot) * 20deg)^T @ R."""
    D = torch.as_tensor(diameter_mm, dtype=t.dtype, device=t.device).reshape(-1, 1)
    dt = trans.to(t.dtype) * (D / 2)
    dR = so3_exp(torch.tanh(rot.to(R.dtype)) * ROT_NORMALIZER_RAD).transpose(-1, -2)
    return dR @ R, t + dt


def to_centered(R: torch.Tensor, t: torch.Tensor, center_obj: Optional[torch.Tensor]) -> torch.Tensor:
    """Poses of the object frame -> poses of the frame centred at center_obj (3,) mm: t_c = t + R c."""
    if center_obj is None:
        return t
    return t + (R @ center_obj.to(t.dtype)[:, None])[..., 0]


def from_centered(R: torch.Tensor, t_c: torch.Tensor, center_obj: Optional[torch.Tensor]) -> torch.Tensor:
    if center_obj is None:
        return t_c
    return t_c - (R @ center_obj.to(t_c.dtype)[:, None])[..., 0]


class LearnedModule:
    """What the learned refiner and scorer share: the network (eval mode), the crop ratio (None:
    the checkpoint's run config ``crop_ratio`` if it had one, else 1.2), autocast and the
    memory-sized batching settings. ``kind`` ("refine" | "score") names the checkpoint to load."""

    kind = ""

    def __init__(
        self,
        net: torch.nn.Module,
        crop_ratio: Optional[float] = None,
        amp: Optional[str] = "fp16",
        memory_budget_mb: float = MEMORY_BUDGET_MB,
        max_batch: Optional[int] = None,
    ):
        self.net = net.eval()
        self.crop_ratio = float(crop_ratio if crop_ratio is not None else getattr(net, "crop_ratio", CROP_RATIO))
        self.amp = amp
        self.memory_budget_mb = memory_budget_mb
        self.max_batch = max_batch
        self.last_batch_size: Optional[int] = None

    @classmethod
    def from_weights(cls, weights_dir=None, device=None, **kw):
        """Load this kind's ``model_best.pth`` from ``weights_dir`` (FoundationPose layout, or a
        small-width trained one). Raises BopInputError naming the missing file and where to obtain it."""
        return cls(load_network(cls.kind, weights_dir, device=default_device(device)), **kw)

    @classmethod
    def from_config(cls, config):
        """From a PipelineConfig: weights_dir, device (and, for the refiner, iterations)."""
        return cls(config)

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def prepare_inputs(self, points_obj, colors, rgb, xyz_map, K, R, t, center_obj=None) -> tuple:
        """The arrays of ``refine_arrays`` / ``score_arrays`` on the network's device, in the frame
        centred at ``center_obj`` (points shifted, t -> t + R c): (points, colors, rgb, xyz_map, K, R,
        t_centred, c or None). Raises ValueError unless R is (N,3,3) and t (N,3)."""
        dev = self.device
        R = as_tensor(R, device=dev)
        t = as_tensor(t, device=dev)
        if R.dim() != 3 or t.dim() != 2 or R.shape[0] != t.shape[0]:
            raise ValueError(f"R must be (N,3,3) and t (N,3); got {tuple(R.shape)} and {tuple(t.shape)}")
        pts = as_tensor(points_obj, device=dev)
        col = as_tensor(colors, device=dev)
        c = None if center_obj is None else as_tensor(center_obj, device=dev).reshape(3)
        if c is not None:
            pts = pts - c
        rgb = rgb.to(dev) if isinstance(rgb, torch.Tensor) else as_tensor(rgb, dtype=torch.uint8, device=dev)
        return pts, col, rgb, as_tensor(xyz_map, device=dev), as_tensor(K, device=dev), R, to_centered(R, t, c), c


class LearnedRefiner(LearnedModule):
    """Refiner protocol implementation around a :class:`~bop_oneviewall.networks.RefineNet`.

    ``refine(ctx, R (N,3,3), t (N,3) mm) -> (R, t)``; ``refine_arrays(...)`` does the same on plain
    tensors. Construct with ``LearnedRefiner.from_weights(weights_dir, device)`` or
    ``LearnedRefiner.from_config(PipelineConfig)``.
    """

    kind = "refine"
    #: one call refines everything (no coarse / fine stages; see refine.base.Refiner)
    stages: tuple[str, ...] = ()

    def __init__(
        self,
        net,
        iterations: int = ITERATIONS,
        crop_ratio: Optional[float] = None,
        amp: Optional[str] = "fp16",
        memory_budget_mb: float = MEMORY_BUDGET_MB,
        max_batch: Optional[int] = None,
    ):
        """``net``: a RefineNet, or a PipelineConfig (then the weights are loaded from its
        ``weights_dir`` onto its ``device`` and ``iterations`` is taken from it; this is what
        ``refine.make_refiner`` calls)."""
        if not isinstance(net, torch.nn.Module):  # a PipelineConfig
            config = net
            net = load_network("refine", config.weights_dir, device=default_device(config.device))
            iterations = config.iterations
        super().__init__(net, crop_ratio, amp, memory_budget_mb, max_batch)
        self.iterations = int(iterations)

    @torch.no_grad()
    def refine_arrays(
        self,
        *,
        points_obj,
        colors,
        rgb,
        xyz_map,
        K,
        diameter_mm,
        R,
        t,
        center_obj=None,
        iterations: Optional[int] = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine N poses (R (N,3,3), t (N,3) mm) against one query.

        points_obj (P,3) mm / colors (P,3) [0,1]: (mirror-fused) reference points in the object frame;
        rgb (H,W,3) query image; xyz_map (H,W,3) mm back-projected query depth; K (3,3);
        diameter_mm: object size D; center_obj (3,) mm: object-frame centre (None = the origin).
        Inputs may be on any device: they are moved to the network's device; outputs are there too.
        """
        dev = self.device
        pts, col, rgb, xyz_map, K, R, t, c = self.prepare_inputs(points_obj, colors, rgb, xyz_map, K, R, t, center_obj)
        n = R.shape[0]
        width = float(getattr(self.net, "width", 1.0))
        bs = batch_size_for(n, dev, self.amp, width, self.memory_budget_mb, self.max_batch)
        self.last_batch_size = bs
        for _ in range(self.iterations if iterations is None else int(iterations)):
            R_new, t_new = torch.empty_like(R), torch.empty_like(t)
            for sl in chunks(n, bs):
                A, B = make_pair_inputs(
                    pts,
                    col,
                    rgb,
                    xyz_map,
                    K,
                    diameter_mm,
                    R[sl],
                    t[sl],
                    crop_ratio=self.crop_ratio,
                    z_min_mm=Z_MIN_REFINE_MM,
                    out_size=int(getattr(self.net, "crop_size", CROP_SIZE)),
                )
                with autocast_context(dev, self.amp):
                    out = self.net(A, B)
                R_new[sl], t_new[sl] = apply_update(R[sl], t[sl], out["trans"].float(), out["rot"].float(), diameter_mm)
            R, t = R_new, t_new
        return R, from_centered(R, t, c)

    def refine(
        self, ctx, R: torch.Tensor, t: torch.Tensor, stage: Optional[str] = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refiner protocol: ``ctx`` is the pipeline's QueryContext (see :func:`context_arrays`);
        ``self.iterations`` network updates. This refiner has no stages (``stage`` must be None)."""
        if stage is not None:
            raise ValueError(f"LearnedRefiner has no stages, got stage={stage!r}")
        check_poses(R, t, "LearnedRefiner.refine")
        a = context_arrays(ctx, self.device)
        return self.refine_arrays(R=R, t=t, **a)


def context_arrays(ctx, device) -> dict:
    """Pull what the networks need out of the pipeline's QueryContext.

    Uses ``ctx.reference`` (Reference: fused points/colours, size_mm, center_obj) and the query
    ``rgb`` (H,W,3), ``depth_mm`` (H,W) or an ``xyz``/``xyz_map`` (H,W,3) mm, ``K`` (3,3); the
    mirror-fused point set is taken from ``ctx.points_obj``/``ctx.colors`` when the context has it.
    """
    ref = getattr(ctx, "reference", None)
    pts = _first(ctx, ("points_obj", "points", "fused_points"))
    col = _first(ctx, ("colors", "fused_colors"))
    if pts is None or col is None:
        if ref is None:
            raise ValueError("QueryContext has neither reference points nor a reference")
        mirror = getattr(ctx, "mirror_fusion", None) or getattr(getattr(ctx, "config", None), "mirror_fusion", "auto")
        pts, col, _ = ref.fused(mirror)
    xyz = _first(ctx, ("xyz_map", "xyz", "query_xyz"))
    K = _first(ctx, ("K", "K_query"))
    if xyz is None:
        depth = _first(ctx, ("depth_mm", "depth"))
        xyz = query_xyz_map(as_tensor(depth, device=device), as_tensor(K, device=device))
    rgb = _first(ctx, ("rgb", "rgb_query", "image"))
    D = _first(ctx, ("diameter_mm", "size_mm"))
    if D is None:
        D = ref.size_mm
    center = _first(ctx, ("center_obj",))
    if center is None and ref is not None:
        center = getattr(ref, "center_obj", None)
    return dict(points_obj=pts, colors=col, rgb=rgb, xyz_map=xyz, K=K, diameter_mm=float(D), center_obj=center)


def _first(obj, names):
    for n in names:
        v = getattr(obj, n, None)
        if v is not None:
            return v
    return None
