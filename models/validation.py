"""Retrieval metrics of patch descriptors: validation P@1 while training, and the fp32 ↔ int8
comparison of `barkid export`."""

from __future__ import annotations

import math

import numpy as np
import torch

from models.networks import PATCH_SIZE


def pair_p1(descriptors: np.ndarray | torch.Tensor) -> float:
    """P@1 of a retrieval among 2·B patches of B points.

    descriptors (B, 2, D): each patch queries the 2B − 1 others (nearest by l2, i.e. by dot
    product for unit vectors); a hit is its own point's other patch.
    """
    d = torch.as_tensor(descriptors, dtype=torch.float32)
    b = d.shape[0]
    flat = d.reshape(2 * b, -1)
    sims = flat @ flat.T
    sims.fill_diagonal_(-math.inf)
    nearest = sims.argmax(dim=1)
    labels = torch.arange(2 * b) // 2
    return float((labels[nearest] == labels).float().mean())


@torch.no_grad()
def describe(net: torch.nn.Module, patches: np.ndarray, device: str = "cpu", chunk: int = 256) -> np.ndarray:
    """Descriptors of uint8 patches (N, 64, 64) → (N, 128) float32, in eval mode."""
    was_training = net.training
    net.eval()
    out = []
    for start in range(0, len(patches), chunk):
        x = torch.from_numpy(np.ascontiguousarray(patches[start:start + chunk])).float()
        out.append(net(x[:, None].to(device)).cpu())
    net.train(was_training)
    return torch.cat(out).numpy() if out else np.zeros((0, 128), np.float32)


def batched_pair_p1(descriptors: np.ndarray, batch_points: int = 50) -> float:
    """Mean `pair_p1` over consecutive batches of `batch_points` points, so that the figure does
    not depend on how many validation points there are.

    descriptors (V, 2, D). The remainder after the last full batch is left out (kept when
    V < batch_points, as a single batch).
    """
    v = len(descriptors)
    if v < batch_points:
        return pair_p1(descriptors)
    scores = [pair_p1(descriptors[s:s + batch_points]) for s in range(0, v - batch_points + 1, batch_points)]
    return float(np.mean(scores))


def validation_p1(net: torch.nn.Module, pairs: np.ndarray, batch_points: int = 50, device: str = "cpu") -> float:
    """`batched_pair_p1` of `net`'s descriptors of the fixed validation set, pairs (V, 2, 64, 64) uint8."""
    v = len(pairs)
    desc = describe(net, pairs.reshape(2 * v, PATCH_SIZE, PATCH_SIZE), device).reshape(v, 2, -1)
    return batched_pair_p1(desc, batch_points)


def patch_retrieval_map(descriptors: np.ndarray) -> float:
    """Mean average precision of patch retrieval: every patch queries all the others and the
    other views of its own point are the relevant ones (the descriptor-level counterpart of the
    image mAP of `barkid eval`, cheap enough to compare fp32 and int8 on every export).

    descriptors (P, V, D) unit vectors of P points seen V times → mAP over the P·V queries.
    """
    points, views = descriptors.shape[:2]
    flat = descriptors.reshape(points * views, -1).astype(np.float32)
    labels = np.repeat(np.arange(points), views)
    precisions = []
    for start in range(0, len(flat), 512):
        sims = flat[start:start + 512] @ flat.T
        rows = np.arange(len(sims))
        sims[rows, start + rows] = -np.inf  # a patch is not its own answer
        order = np.argsort(-sims, axis=1, kind="stable")[:, :-1]
        hits = labels[order] == labels[start:start + 512, None]
        ranks = np.cumsum(hits, axis=1)
        precision_at_hit = np.where(hits, ranks / np.arange(1, hits.shape[1] + 1), 0.0)
        precisions.append(precision_at_hit.sum(axis=1) / (views - 1))
    return float(np.concatenate(precisions).mean())
