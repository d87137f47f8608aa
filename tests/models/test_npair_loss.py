"""The N-pair-mc loss and the pair P@1 used for validation, on cases computed by hand."""

import math

import numpy as np
import pytest
import torch

from models.loss import npair_mc_loss
from models.validation import pair_p1


def test_perfectly_separated_embeddings_give_a_low_loss_and_confused_ones_a_high_one():
    anchors = torch.eye(8)[:4]  # 4 orthogonal unit vectors
    separated = npair_mc_loss(anchors, anchors.clone(), scale=10.0)
    # Logits: 10 on the diagonal, 0 elsewhere → log(1 + 3·e^-10).
    assert float(separated) == pytest.approx(math.log(1 + 3 * math.exp(-10)), rel=1e-3)
    assert float(separated) < 1e-3
    confused = npair_mc_loss(anchors, anchors[[1, 2, 3, 0]], scale=10.0)
    assert float(confused) > 9.0


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_loss_matches_a_hand_computation_on_two_pairs(scale):
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    theta = math.radians(30)
    p = torch.tensor([[math.cos(theta), math.sin(theta)], [0.0, -1.0]])
    # Sohn 2016: L = 1/N Σ_i log(1 + Σ_{j≠i} exp(a_i·p_j − a_i·p_i)), logits times the scale.
    # i=1: a1·p1 = cos30, a1·p2 = 0;  i=2: a2·p2 = −1, a2·p1 = sin30 = 0.5.
    by_hand = 0.5 * (math.log(1 + math.exp(scale * (0 - math.cos(theta))))
                     + math.log(1 + math.exp(scale * (0.5 - (-1.0)))))
    assert float(npair_mc_loss(a, p, scale)) == pytest.approx(by_hand, rel=1e-6)


def test_loss_gradient_pulls_positives_together():
    torch.manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(6, 16), dim=1).requires_grad_()
    p = torch.nn.functional.normalize(torch.randn(6, 16), dim=1)
    npair_mc_loss(a, p, 10.0).backward()
    with torch.no_grad():
        moved = torch.nn.functional.normalize(a - 0.01 * a.grad, dim=1)
        assert float((moved * p).sum(1).mean()) > float((a * p).sum(1).mean())


def test_mismatched_shapes_are_refused():
    with pytest.raises(ValueError):
        npair_mc_loss(torch.zeros(3, 4), torch.zeros(2, 4))


def test_pair_p1_counts_the_other_patch_of_the_same_point_as_the_hit():
    points = np.eye(4, dtype=np.float32)
    perfect = np.stack([points, points], axis=1)  # (4, 2, 4)
    assert pair_p1(perfect) == 1.0
    # Point 1's second patch is made to look like point 0: it finds 0a/0b (a miss), everything
    # else still finds its own pair (1a's nearest is 1b, its only non-orthogonal neighbour).
    confused = perfect.copy()
    confused[1, 1] = (points[0] + 0.1 * points[1]) / np.linalg.norm(points[0] + 0.1 * points[1])
    assert pair_p1(confused) == pytest.approx(7 / 8)
