"""Heatmap pixel accuracy (thesis Fig. 5.12): ``caret.metrics.pixel_accuracy_curve``."""

import math

import numpy as np
import torch

from caret.metrics import pixel_accuracy_curve


def test_known_answers_with_exact_thresholds():
    true = torch.zeros(4, 2)
    pred = torch.tensor([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [-10.0, 0.0]])  # distances 0, 5, 10, 10
    acc = pixel_accuracy_curve(pred, true, [0.0, 4.9, 5.0, 9.99, 10.0, 11.0])
    assert acc.dtype == torch.float64 and acc.shape == (6,)
    # a distance equal to the threshold is a hit
    assert acc.tolist() == [0.25, 0.25, 0.5, 0.5, 1.0, 1.0]


def test_batched_inputs_broadcast_and_numpy():
    pred = np.array([[[1.0, 1.0], [2.0, 2.0]], [[5.0, 1.0], [2.0, 7.0]]])  # (2, 2, 2)
    true = np.array([1.0, 1.0])  # one true pixel for all
    acc = pixel_accuracy_curve(pred, true, np.array([0.0, math.sqrt(2), 4.0, 6.0]))
    # distances: 0, sqrt(2), 4, sqrt(37) ~ 6.08
    assert torch.allclose(acc, torch.tensor([0.25, 0.5, 0.75, 0.75], dtype=torch.float64))


def test_monotone_in_the_threshold_and_bounded():
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(200, 2, generator=g) * 64
    true = torch.rand(200, 2, generator=g) * 64
    thresholds = torch.linspace(0, 100, 101)
    acc = pixel_accuracy_curve(pred, true, thresholds)
    assert (acc.diff() >= 0).all()
    assert acc[0] == 0.0 and acc[-1] == 1.0  # the largest distance in a 64 x 64 square is < 91 px


def test_float64_keeps_subpixel_distances_far_from_the_origin():
    true = torch.tensor([[1.0e6, 1.0e6]], dtype=torch.float64)
    pred = true + torch.tensor([[0.375, 0.5]], dtype=torch.float64)  # exactly 0.625 px away
    assert pixel_accuracy_curve(pred, true, [0.62, 0.625]).tolist() == [0.0, 1.0]
    pred32 = pred.float()  # float32 inputs are converted first: 1e6 + 0.375 is exact in float32 too
    assert pixel_accuracy_curve(pred32, true.float(), [0.625]).tolist() == [1.0]


def test_empty_set_gives_nan():
    acc = pixel_accuracy_curve(torch.zeros(0, 2), torch.zeros(0, 2), [1.0, 2.0, 8.0])
    assert acc.shape == (3,) and acc.dtype == torch.float64 and torch.isnan(acc).all()
