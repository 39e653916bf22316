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
