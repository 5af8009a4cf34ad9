"""The paper's training losses.

L_refine = E[ ||dt - dt*||_2 + ||dR - dR*||_F ],   dR* = R* R^T,  dt* = t* - t
    dt, dR are the network's update (refine/learned.py: dt = trans * D/2, dR = Rodrigues(tanh(rot) 20deg)^T);
    dt is measured in units of D/2 (dt / (D/2)) so that both terms are unitless and of the same
    order (the network predicts exactly this normalised quantity).
L_conf = - sum_n p*_n log p_n,  p* = softmax(-E_n / sigma),  p = softmax(s_n) over a query's hypotheses,
    E_n = ||log(R* R_n^T)||_2 (radians) + ||t_n - t*||_2 / D (unitless: translation error in diameters).
"""

from __future__ import annotations

import torch

from ..geometry import so3_exp, so3_log
from ..refine.learned import ROT_NORMALIZER_RAD

#: temperature of the confidence targets (E units: radians / diameters)
SIGMA = 0.1


#: the loss's small-angle threshold of :func:`~bop_oneviewall.geometry.so3_exp` (rad): float32
#: 1 - cos(theta) is inexact below it, and the gradient stays finite at w = 0 (zero-initialised
#: heads output exactly 0). Inference keeps so3_exp's default (1e-4): the ICP's last updates are
#: smaller than 1e-3 rad, and a new threshold there would move its poses by float rounding.
SMALL_ANGLE_RAD = 1e-3


def refine_targets(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor):
    """dR* = R* R^T (N,3,3) and dt* = t* - t (N,3) mm for hypotheses R (N,3,3), t (N,3) and GT (N|1,3,3), (N|1,3)."""
    return R_gt @ R.transpose(-1, -2), t_gt - t


def refine_loss(
    trans: torch.Tensor,
    rot: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    diameter_mm,
) -> torch.Tensor:
    """L_refine (scalar) from raw network outputs trans/rot (N,3) at hypotheses (R, t) with GT (R_gt, t_gt)."""
    dR_star, dt_star = refine_targets(R, t, R_gt, t_gt)
    half = torch.as_tensor(diameter_mm, dtype=trans.dtype, device=trans.device).reshape(-1, 1) / 2
    dR = so3_exp(torch.tanh(rot) * ROT_NORMALIZER_RAD, small_angle_rad=SMALL_ANGLE_RAD).transpose(-1, -2)
    lt = (trans - dt_star / half).norm(dim=-1)
    lr = (dR - dR_star).flatten(1).norm(dim=-1)
    return (lt + lr).mean()


def pose_energy(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, diameter_mm) -> torch.Tensor:
    """E_n (N,) = rotation error (rad, ||log(R* R_n^T)||) + translation error / D."""
    D = torch.as_tensor(diameter_mm, dtype=t.dtype, device=t.device)
    w = so3_log(R_gt @ R.transpose(-1, -2))
    return w.norm(dim=-1) + (t - t_gt).norm(dim=-1) / D


def conf_loss(logits: torch.Tensor, energy: torch.Tensor, sigma: float = SIGMA) -> torch.Tensor:
    """L_conf for G groups: logits (G, L), energies (G, L) -> mean over groups of the soft cross-entropy."""
    target = torch.softmax(-energy / sigma, dim=-1)
    return -(target * torch.log_softmax(logits, dim=-1)).sum(-1).mean()
