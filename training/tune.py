"""Hyperparameter comparison for the correction filter on data that `lfc train` never reports.

    python -m training.tune ['{"key_symmetry": false, "weight_decay": 1e-2}'] [--seeds 1-20]

For each `lfc train` seed (default 1-20; seed 0 is the one reported, so it is left out), the
network is trained exactly as `lfc train` trains it (same data, split and network streams) with
the given SAEFilterClassifier keyword arguments, and scored on its validation split and on one
tuning set: N_TUNE samples drawn from the data model (training/dataset.py) with its own seed
TUNE_SEED. The data model is the generator of every split, so the tuning set is more validation
data from the same distribution; TUNE_SEED is none of the data, split, fresh or network seeds of
the seeds compared (checked), and neither the test splits nor the fresh sets are ever scored.
Prints one JSON line: errors per seed on the tuning set and on validation, and their means.
"""
from __future__ import annotations

import argparse
import functools
import json
from multiprocessing import Pool

import numpy as np

from training.dataset import DataModel, Dataset, DatasetConfig
from training.model import SAEFilterClassifier
from training.train import seed_streams, seeded_splits

TUNE_SEED = 0x74756E65  # "tune"
N_TUNE = 20_000


@functools.lru_cache(maxsize=1)
def tuning_set(n: int = N_TUNE) -> Dataset:
    """The tuning samples (ceiling 0.9939 at the default size: 122 uncorrected slips)."""
    return DataModel(DatasetConfig(), TUNE_SEED).sample(n)


def score_seed(seed: int, kwargs: dict) -> dict:
    """Train as `lfc train --seed seed` does, with kwargs; errors on the tuning set and on val."""
    streams = seed_streams(seed)
    if TUNE_SEED in streams.values():
        raise ValueError(f"seed {seed} uses the tuning seed {TUNE_SEED}")
    parts = seeded_splits(seed, DatasetConfig().n_samples)
    train, val = parts["train"], parts["val"]
    clf = SAEFilterClassifier(random_state=streams["net"], **kwargs).fit(train.X, train.y)
    tune = tuning_set()
    errors = {name: int((clf.predict(d.X) != (d.y == 1)).sum()) for name, d in (("tune", tune), ("val", val))}
    return {"seed": seed, **errors}


def _score(args: tuple[int, dict]) -> dict:
    return score_seed(*args)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.tune", description=__doc__.splitlines()[0])
    p.add_argument("kwargs", nargs="?", default="{}", help="SAEFilterClassifier keyword arguments as JSON")
    p.add_argument("--seeds", default="1-20", help="first-last lfc train seeds (default 1-20)")
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args(argv)
    kwargs = json.loads(args.kwargs)
    first, last = (int(v) for v in args.seeds.split("-"))
    with Pool(args.jobs) as pool:
        rows = pool.map(_score, [(s, kwargs) for s in range(first, last + 1)])
    tune, val = [r["tune"] for r in rows], [r["val"] for r in rows]
    print(json.dumps({"kwargs": kwargs, "seeds": [r["seed"] for r in rows], "tune_errors": tune, "val_errors": val,
                      "mean_tune_errors": float(np.mean(tune)), "sum_val_errors": int(sum(val))}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
