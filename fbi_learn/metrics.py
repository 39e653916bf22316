"""Contact-prediction metrics (micro-averaged over frames and keypoints)."""

from __future__ import annotations

import torch


def contact_metrics(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    """Accuracy, precision, recall, F1 and IoU of boolean ``pred`` vs ``gt`` (same shape).

    Precision / recall / F1 / IoU are 0 when their denominator is 0 (e.g. the
    all-zero baseline has precision 0), so no NaN reaches a table.
    """
    pred, gt = pred.bool(), gt.bool()
    tp = float((pred & gt).sum())
    fp = float((pred & ~gt).sum())
    fn = float((~pred & gt).sum())
    n = float(gt.numel())

    def ratio(a: float, b: float) -> float:
        return a / b if b > 0 else 0.0

    prec, rec = ratio(tp, tp + fp), ratio(tp, tp + fn)
    return {"accuracy": ratio(n - fp - fn, n), "precision": prec, "recall": rec,
            "f1": ratio(2 * prec * rec, prec + rec), "iou": ratio(tp, tp + fp + fn),
            "contact_rate": ratio(tp + fn, n)}


def best_f1_threshold(prob: torch.Tensor, gt: torch.Tensor, default: float = 0.5) -> tuple[float, float]:
    """(threshold, F1) of the rule ``prob > threshold`` that maximises contact F1 of ``prob`` vs ``gt``.

    Every cut between two distinct probabilities is tried; the threshold is the midpoint of
    the cut, so it does not sit on a probability. ``default`` (F1 0) when ``gt`` has no positive.
    """
    p = prob.flatten().double()
    g = gt.flatten().bool()
    n_pos = int(g.sum())
    if n_pos == 0:
        return default, 0.0
    p, order = torch.sort(p, descending=True)
    g = g[order]
    tp = torch.cumsum(g, 0).double()
    n_pred = torch.arange(1, len(p) + 1, dtype=torch.float64)
    f1 = 2 * tp / (n_pred + n_pos)
    cut = torch.ones_like(g)
    cut[:-1] = p[:-1] > p[1:]  # a cut after i predicts all of p[:i + 1]; only between distinct values
    f1 = torch.where(cut, f1, torch.full_like(f1, -1.0))
    i = int(torch.argmax(f1))
    below = float(p[i + 1]) if i + 1 < len(p) else 0.0
    return (float(p[i]) + below) / 2, float(f1[i])
