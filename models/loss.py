"""The N-pair-mc loss (Sohn 2016) that `barkid train` minimises."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def npair_mc_loss(anchors: torch.Tensor, positives: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """N-pair-mc loss (Sohn 2016), without its l2 regulariser.

    anchors, positives (N, D): row i of both is the same point. Loss
    (1/N) Σ_i log(1 + Σ_{j≠i} exp(s·a_i·p_j − s·a_i·p_i)), which equals the cross-entropy of
    the logits s·A·Pᵀ against the diagonal.
    """
    if anchors.shape != positives.shape or anchors.dim() != 2:
        raise ValueError(f"anchors and positives must both be (N, D), got {tuple(anchors.shape)} "
                         f"and {tuple(positives.shape)}")
    logits = scale * anchors @ positives.T
    return F.cross_entropy(logits, torch.arange(len(anchors), device=anchors.device))
