"""The whole training run behind `lfc train` (paper III.A, Table 3, Fig. 3).

seed -> independent streams (numpy SeedSequence) for the data, the 70/15/15 split, the fresh
test set and the network; data from training/dataset.py; the 13-(5-4-3)-1 SAE network of
training/model.py fitted on the training split only; metrics per split as Table 3 (n, MSE, R)
plus accuracy and precision/recall of "not meant"; the best single interval threshold (fitted
on the training split) as the baseline; export to ONNX and a torch/onnxruntime parity check on
the test split; the learning curve as a PNG (Fig. 3).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from training.dataset import DataModel, Dataset, DatasetConfig, split_indices
from training.export import parity, write_onnx
from training.metrics import fit_threshold, split_metrics, threshold_accuracy
from training.model import SAEFilterClassifier


def seed_streams(seed: int) -> dict[str, int]:
    """Independent seeds for data, split, fresh set and network, derived from one seed."""
    data, split, fresh, net = np.random.SeedSequence(seed).generate_state(4)
    return {"data": int(data), "split": int(split), "fresh": int(fresh), "net": int(net)}


def seeded_splits(seed: int, n: int = 288, config: DatasetConfig | None = None) -> dict[str, Dataset]:
    """The data set of `lfc train --seed seed` split 70/15/15 (stratified by label): train, val, test."""
    streams = seed_streams(seed)
    data = DataModel(config or DatasetConfig(), streams["data"]).sample(n)
    idx = split_indices(n, streams["split"], stratify=data.y)
    return {k: data.subset(v) for k, v in zip(("train", "val", "test"), idx)}


def train_filter(seed: int = 0, n: int = 288, out: str | Path | None = None, png: str | Path | None = None,
                 n_fresh: int = 10_000, config: DatasetConfig | None = None,
                 classifier: SAEFilterClassifier | None = None) -> dict:
    """Train, evaluate and (if out) export the filter; returns the `lfc train --json` object."""
    streams = seed_streams(seed)
    config = config or DatasetConfig()
    parts = seeded_splits(seed, n, config)
    fresh = DataModel(config, streams["fresh"]).sample(n_fresh)
    clf = classifier or SAEFilterClassifier(random_state=streams["net"])
    clf.fit(parts["train"].X, parts["train"].y, {k: (parts[k].X, parts[k].y) for k in ("val", "test")})
    result: dict = {}
    for k, p in {**parts, "fresh": fresh}.items():
        # with the best accuracy any filter can reach on the samples (training/dataset.py)
        result[k] = {**split_metrics(p.y, clf.predict_proba(p.X)), "ceiling": p.ceiling()}
    tau = fit_threshold(parts["train"].interval_s, parts["train"].y)
    result["threshold_baseline"] = {
        "threshold_s": tau,
        "accuracy": threshold_accuracy(parts["test"].interval_s, parts["test"].y, tau),
        "fresh_accuracy": threshold_accuracy(fresh.interval_s, fresh.y, tau),
    }
    result["onnx_max_abs_diff"] = None
    if out is not None:
        meta = {"lfc_train_seed": str(seed), "lfc_train_n": str(n)}
        write_onnx(clf.net_, out, config.interval_cap_s, meta)
        result["onnx_max_abs_diff"] = parity(clf.net_, out, parts["test"].X)
        result["out"] = str(out)
    result["epochs"] = clf.n_epochs_
    result["seed"] = seed
    if png is not None:
        result["png"] = str(plot_learning_curve(clf, png))
    return result


def plot_learning_curve(clf: SAEFilterClassifier, path: str | Path) -> Path:
    """Fig. 3: MSE per epoch on train / val / test (log scale), and the SAE pre-training losses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2 if clf.pretrain_history_ else 1, figsize=(10 if clf.pretrain_history_ else 6, 4), squeeze=False)
    ax = axes[0, 0]
    for name, curve in clf.mse_history_.items():
        ax.semilogy(np.arange(1, len(curve) + 1), curve, label=name)
    ax.set(xlabel="epoch", ylabel="MSE", title="Correction filter fine-tuning (paper Fig. 3)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    if clf.pretrain_history_:
        ax = axes[0, 1]
        for i, curve in enumerate(clf.pretrain_history_):
            ax.semilogy(np.arange(1, len(curve) + 1), curve, label=f"autoencoder {i + 1}")
        ax.set(xlabel="epoch", ylabel="reconstruction MSE", title="SAE layer-wise pre-training")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def format_table(result: dict) -> str:
    """A human-readable Table 3."""
    lines = [f"{'split':<8}{'n':>7}{'MSE':>9}{'R':>8}{'acc':>8}{'P(not)':>8}{'R(not)':>8}{'ceiling':>9}"]
    for k in ("train", "val", "test", "fresh"):
        m = result[k]
        lines.append(f"{k:<8}{m['n']:>7}{m['mse']:>9.4f}{m['r']:>8.4f}{m['accuracy']:>8.4f}"
                     f"{m['precision_not_meant']:>8.3f}{m['recall_not_meant']:>8.3f}{m['ceiling']:>9.4f}")
    tb = result["threshold_baseline"]
    lines.append(f"threshold baseline (interval < {tb['threshold_s']:.3f} s -> not meant): "
                 f"test {tb['accuracy']:.4f}, fresh {tb['fresh_accuracy']:.4f}")
    if result.get("onnx_max_abs_diff") is not None:
        lines.append(f"onnx vs torch max |diff| on test: {result['onnx_max_abs_diff']:.2e} ({result.get('out')})")
    return "\n".join(lines)
