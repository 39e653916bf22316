import pytest
import torch

from fbi_learn.metrics import best_f1_threshold, contact_metrics


def test_best_f1_threshold_picks_the_f1_maximising_cut():
    prob = torch.tensor([[0.9, 0.8, 0.7, 0.4], [0.35, 0.3, 0.2, 0.1]])
    gt = torch.tensor([[1, 0, 1, 0], [1, 0, 0, 0]]).bool()
    thr, f1 = best_f1_threshold(prob, gt)
    # cuts: top 1 -> F1 0.5, top 3 -> 0.667, top 5 -> 0.75 (3 of 3 positives, 2 false), top 8 -> 0.545
    assert 0.3 < thr < 0.35 and f1 == pytest.approx(0.75)
    assert contact_metrics(prob > thr, gt)["f1"] == pytest.approx(f1)
    assert contact_metrics(prob > 0.5, gt)["f1"] < f1  # the fixed threshold is worse here


def test_best_f1_threshold_does_not_split_tied_probabilities():
    prob = torch.tensor([0.9, 0.6, 0.6, 0.1])
    gt = torch.tensor([True, True, False, False])
    thr, f1 = best_f1_threshold(prob, gt)
    # splitting the tie would claim F1 1 (top 2) that no threshold can realise; top 3 gives 0.8
    assert thr == pytest.approx(0.35) and f1 == pytest.approx(0.8)
    assert f1 == pytest.approx(contact_metrics(prob > thr, gt)["f1"])


def test_best_f1_threshold_without_positives_is_the_default():
    assert best_f1_threshold(torch.rand(10), torch.zeros(10, dtype=torch.bool), default=0.5) == (0.5, 0.0)
