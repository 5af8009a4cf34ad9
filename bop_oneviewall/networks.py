"""FoundationPose-format refiner and scorer networks (the paper's CNN-ViT refiner and attention scorer).

The module structure and parameter names reproduce exactly the ``state_dict`` layout of the public
FoundationPose checkpoints (refiner ``2023-10-28-18-33-37``, scorer ``2024-01-11-20-02-45``), so their
``model_best.pth`` loads with ``strict=True`` (see :mod:`bop_oneviewall.weights`). The layout is
pinned by ``../shared/fixtures/foundationpose_format/manifest.json`` and a golden-output test.

Both networks take two 6-channel images of 160 x 160 (channels: RGB in [0, 1], then XYZ normalised
as ``(xyz - t_hypothesis) / (D / 2)``), ``A`` = projected reference at the hypothesis, ``B`` = query crop.

Architecture (width multiplier ``w`` = 1 for the checkpoint layout; ``c = 64 w``)::

    shared encoder (applied to A and B alike, "encodeA" / "encoderA"):
        ConvBNReLU(6 -> c, 7x7, s2) -> ConvBNReLU(c -> 2c, 3x3, s2) -> BasicBlock(2c) x 2      (2c x 40 x 40)
    concat(A feat, B feat) (4c channels), "encodeAB" / "encoderAB":
        BasicBlock(4c) x 2 -> ConvBNReLU(4c -> 8c, 3x3, s2) -> BasicBlock(8c) x 2             (8c x 20 x 20)
    tokens: 400 x 8c (row-major over the 20 x 20 map) + sinusoidal positional table ("pos_embed.pe")
    refiner: trans_head / rot_head = TransformerEncoderLayer(d 8c, 4 heads, ff 8c, post-norm, ReLU)
             then Linear(8c -> 3), averaged over the tokens  -> trans (N,3), rot (N,3) (axis-angle)
    scorer:  att = MultiheadAttention over each pair's tokens, token mean -> (N, 8c);
             att_cross = MultiheadAttention across the L hypotheses of a group; linear(8c -> 1)
             -> score_logit (N/L, L)

Every conv has a bias and is followed by BatchNorm (``use_BN``); modules are used in eval mode at
inference (BN running statistics, no dropout). A small-width variant (``width < 1``) exists only for
CPU training; its checkpoints are a different layout (see :mod:`bop_oneviewall.weights`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .crops import CROP_SIZE  # the network input side (px), defined with the crops

#: input channels: RGB [0, 1] then normalised XYZ
C_IN = 6
#: number of attention heads in every attention layer
N_HEADS = 4
#: length of the positional table (tokens of a 160 x 160 crop)
MAX_TOKENS = 400


def sinusoidal_table(n_positions: int, d_model: int) -> torch.Tensor:
    """Standard sinusoidal positional table, ``(1, n_positions, d_model)`` float32.

    ``pe[p, 2i] = sin(p / 10000^(2i/d))``, ``pe[p, 2i+1] = cos(p / 10000^(2i/d))``.
    """
    pos = torch.arange(n_positions, dtype=torch.float32)[:, None]
    inv_freq = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
    pe = torch.zeros(n_positions, d_model, dtype=torch.float32)
    pe[:, 0::2] = torch.sin(pos * inv_freq)
    pe[:, 1::2] = torch.cos(pos * inv_freq)
    return pe[None]


class PositionalEmbedding(nn.Module):
    """Adds the fixed sinusoidal table (buffer ``pe``, shape (1, max_len, d_model)) to tokens (B, T, d)."""

    def __init__(self, d_model: int, max_len: int = MAX_TOKENS):
        super().__init__()
        self.register_buffer("pe", sinusoidal_table(max_len, d_model))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pe[:, : x.shape[1]].to(x.dtype)


class ConvBNReLU(nn.Module):
    """``net = Sequential(Conv2d(bias), BatchNorm2d, ReLU)``, 'same' padding for odd kernels."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(c_in, c_out, kernel_size, stride, padding=(kernel_size - 1) // 2, bias=True),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class BasicBlock(nn.Module):
    """ResNet basic block with identity shortcut: relu(bn2(conv2(relu(bn1(conv1 x)))) + x); convs have biases."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, 1, padding=1, bias=True)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, padding=1, bias=True)
        self.bn2 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + x)


def _encoder_single(c: int) -> nn.Sequential:
    return nn.Sequential(
        ConvBNReLU(C_IN, c, kernel_size=7, stride=2),
        ConvBNReLU(c, 2 * c, kernel_size=3, stride=2),
        BasicBlock(2 * c),
        BasicBlock(2 * c),
    )


def _encoder_pair(c: int) -> nn.Sequential:
    return nn.Sequential(
        BasicBlock(4 * c),
        BasicBlock(4 * c),
        ConvBNReLU(4 * c, 8 * c, kernel_size=3, stride=2),
        BasicBlock(8 * c),
        BasicBlock(8 * c),
    )


def _channels(width: float) -> int:
    c = int(round(64 * width))
    if c < N_HEADS or (8 * c) % N_HEADS or (8 * c) % 2:
        raise ValueError(f"width {width} gives {c} base channels; need 8*c divisible by {N_HEADS}")
    return c


def _check_pair(A: torch.Tensor, B: torch.Tensor) -> None:
    if A.ndim != 4 or A.shape != B.shape or A.shape[1] != C_IN:
        raise ValueError(f"A and B must both be (N, {C_IN}, H, W); got {tuple(A.shape)} and {tuple(B.shape)}")
    n_tok = (A.shape[2] // 8) * (A.shape[3] // 8)
    if n_tok > MAX_TOKENS or A.shape[2] % 8 or A.shape[3] % 8:
        raise ValueError(
            f"crops must be at most {CROP_SIZE} x {CROP_SIZE} and a multiple of 8; got {tuple(A.shape[2:])}"
        )


def _pair_tokens(
    enc_single: nn.Module, enc_pair: nn.Module, pos: PositionalEmbedding, A: torch.Tensor, B: torch.Tensor
) -> torch.Tensor:
    """(N,6,H,W) x 2 -> tokens (N, H/8 * W/8, 8c) with positions added; A and B go through one encoder pass."""
    n = A.shape[0]
    feats = enc_single(torch.cat([A, B], dim=0))
    ab = enc_pair(torch.cat([feats[:n], feats[n:]], dim=1))
    return pos(ab.flatten(2).transpose(1, 2))


class RefineNet(nn.Module):
    """FoundationPose refiner. ``forward(A, B)`` with A, B (N, 6, 160, 160) ->
    ``{"trans": (N, 3), "rot": (N, 3)}`` (raw outputs; the update rule is in refine/learned.py:
    dt = trans * D/2, w = tanh(rot) * 20 deg).

    ``width`` = 1 gives the checkpoint layout (16.8 M parameters); smaller widths are for CPU training.
    ``dropout``: of the transformer layers in training mode (PyTorch's default 0.1, as the checkpoint was
    trained; 0 speeds CPU training up, the attention dropout dominating its cost). No effect in eval mode.
    """

    def __init__(self, width: float = 1.0, dropout: float = 0.1):
        super().__init__()
        c = _channels(width)
        d = 8 * c
        self.width = width
        self.encodeA = _encoder_single(c)
        self.encodeAB = _encoder_pair(c)
        self.pos_embed = PositionalEmbedding(d, MAX_TOKENS)
        self.trans_head = nn.Sequential(
            nn.TransformerEncoderLayer(d_model=d, nhead=N_HEADS, dim_feedforward=d, dropout=dropout, batch_first=True),
            nn.Linear(d, 3),
        )
        self.rot_head = nn.Sequential(
            nn.TransformerEncoderLayer(d_model=d, nhead=N_HEADS, dim_feedforward=d, dropout=dropout, batch_first=True),
            nn.Linear(d, 3),
        )

    def forward(self, A: torch.Tensor, B: torch.Tensor) -> dict[str, torch.Tensor]:
        _check_pair(A, B)
        tok = _pair_tokens(self.encodeA, self.encodeAB, self.pos_embed, A, B)
        return {"trans": self.trans_head(tok).mean(dim=1), "rot": self.rot_head(tok).mean(dim=1)}


class ScoreNet(nn.Module):
    """FoundationPose scorer (multi-pair). ``forward(A, B, L)`` with A, B (G*L, 6, 160, 160), the
    hypotheses of each group contiguous -> ``{"score_logit": (G, L)}`` (higher = better; comparable
    within a group only).

    ``extract_feat(A, B)`` -> (N, 8c) per-pair features (self-attention over the pair's tokens, token mean).
    """

    def __init__(self, width: float = 1.0):
        super().__init__()
        c = _channels(width)
        d = 8 * c
        self.width = width
        self.encoderA = _encoder_single(c)
        self.encoderAB = _encoder_pair(c)
        self.att = nn.MultiheadAttention(d, N_HEADS, bias=True, batch_first=True)
        self.att_cross = nn.MultiheadAttention(d, N_HEADS, bias=True, batch_first=True)
        self.pos_embed = PositionalEmbedding(d, MAX_TOKENS)
        self.linear = nn.Linear(d, 1)

    def extract_feat(self, A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
        _check_pair(A, B)
        tok = _pair_tokens(self.encoderA, self.encoderAB, self.pos_embed, A, B)
        tok, _ = self.att(tok, tok, tok, need_weights=False)
        return tok.mean(dim=1)

    def group_logits(self, feat: torch.Tensor, L: int) -> torch.Tensor:
        """Per-pair features (G*L, d) (groups contiguous) -> logits (G, L): attention across the
        hypotheses of each group, then the linear head. Lets callers extract features in
        memory-sized chunks and still score a whole group together."""
        L = int(L)
        if L < 1 or feat.shape[0] % L:
            raise ValueError(f"batch of {feat.shape[0]} pairs is not a whole number of groups of L={L}")
        x = feat.reshape(-1, L, feat.shape[-1])
        x, _ = self.att_cross(x, x, x, need_weights=False)
        return self.linear(x).reshape(-1, L)

    def forward(self, A: torch.Tensor, B: torch.Tensor, L: int) -> dict[str, torch.Tensor]:
        if int(L) < 1 or A.shape[0] % int(L):
            raise ValueError(f"batch of {A.shape[0]} pairs is not a whole number of groups of L={L}")
        return {"score_logit": self.group_logits(self.extract_feat(A, B), L)}


def layout(model: nn.Module) -> list[tuple[str, list[int], str]]:
    """The model's state_dict layout as (key, shape, dtype name) in order, as in manifest.json."""
    return [(k, list(v.shape), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]
