"""Metrics of the correction filter as the paper's Table 3 reports them, plus a baseline.

Table 3 gives, per split, the number of samples, the MSE of the network output against the 0/1
target and R, the Pearson correlation of output and target. We add accuracy and the precision
and recall of the "not meant" class (the presses the filter exists to catch), and the best
single interval threshold rule ("interval < tau -> not meant") as a baseline to beat.
"""
from __future__ import annotations

import numpy as np


def split_metrics(y: np.ndarray, p: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    """n, mse, r (Table 3), accuracy, precision/recall of "not meant"; y 1 = meant, p = P(meant)."""
    y = np.asarray(y, dtype=float).reshape(-1)
    p = np.asarray(p, dtype=float).reshape(-1)
    meant = p >= threshold
    truth = y == 1
    flagged, errors = ~meant, ~truth
    r = float(np.corrcoef(p, y)[0, 1]) if len(y) > 1 and p.std() > 0 and y.std() > 0 else float("nan")
    return {
        "n": int(len(y)),
        "mse": float(np.mean((p - y) ** 2)) if len(y) else float("nan"),
        "r": r,
        "accuracy": float(np.mean(meant == truth)) if len(y) else float("nan"),
        "precision_not_meant": float(np.mean(errors[flagged])) if flagged.any() else float("nan"),
        "recall_not_meant": float(np.mean(flagged[errors])) if errors.any() else float("nan"),
    }


def fit_threshold(interval_s: np.ndarray, y: np.ndarray) -> float:
    """The tau maximising the accuracy of "interval < tau -> not meant" on (interval_s, y)."""
    u = np.unique(np.asarray(interval_s, dtype=float))
    taus = np.concatenate([[0.0], (u[:-1] + u[1:]) / 2, [np.inf]])
    accs = [threshold_accuracy(interval_s, y, t) for t in taus]
    return float(taus[int(np.argmax(accs))])


def threshold_accuracy(interval_s: np.ndarray, y: np.ndarray, tau_s: float) -> float:
    """Accuracy of the rule "interval < tau_s -> not meant" (no next key = the cap, so meant)."""
    return float(np.mean((np.asarray(interval_s) >= tau_s) == (np.asarray(y) == 1)))
