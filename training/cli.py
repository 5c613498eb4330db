"""`lfc train`: train the correction filter (paper III.A, Table 3, Fig. 3) and export the ONNX.

    lfc train [--seed N] [--n N] [--out PATH] [--png PATH] [--json]

Needs the 'train' extra (torch, onnx, matplotlib); without it, a one-line message and exit 2.
The last stdout line with --json is the metrics object (see training/train.py).
Exit codes: 0 done, 1 torch and onnxruntime disagree on the test split (> 1e-5), 2 bad usage
(also an --out or --png that cannot be written, found before training).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from companion.filter import DEFAULT_MODEL_PATH
from lfc.learn import seed_int  # the same seed check as `lfc learn`

MISSING_EXTRA = "lfc train needs the 'train' extra: pip install -e '.[train]'"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lfc train", description="train and export the correction filter (paper III.A)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of data, split and network (default 0)")
    p.add_argument("--n", type=int, default=288, help="number of generated samples (default 288, as the paper)")
    p.add_argument("--out", type=Path, default=DEFAULT_MODEL_PATH, help="ONNX file to write (default models/filter.onnx)")
    p.add_argument("--png", type=Path, default=None, help="learning-curve PNG (default out/train/learning_curve.png)")
    p.add_argument("--fresh", type=int, default=10_000, help="size of the fresh test set from another seed")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON line last")
    return p


def _unwritable(path: Path) -> str | None:
    """Why a file cannot be written at `path` (its folder made if missing), or None: checked
    before training, so that a bad --out or --png fails at once, not after the work."""
    if path.is_dir():
        return "it is a folder"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as err:
        return f"{err.strerror or err} ({err.filename or path.parent})"
    return None


def main(argv: list[str] | None = None) -> int:
    """Parse, train, export, report; see the module docstring."""
    args = _parser().parse_args(argv)
    if args.n < 20 or args.fresh < 1:
        print(f"lfc train: --n must be >= 20 and --fresh >= 1 (got {args.n}, {args.fresh})", file=sys.stderr)
        return 2
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError:
        print(MISSING_EXTRA, file=sys.stderr)
        return 2
    from training.train import format_table, train_filter

    png = args.png or Path(DEFAULT_MODEL_PATH).parent.parent / "out" / "train" / "learning_curve.png"
    for option, path in (("--out", args.out), ("--png", png)):
        problem = _unwritable(path)
        if problem:
            print(f"lfc train: error: cannot write {option} {path}: {problem}", file=sys.stderr)
            return 2
    result = train_filter(seed=args.seed, n=args.n, out=args.out, png=png, n_fresh=args.fresh)
    print(format_table(result))
    if args.json:
        print(json.dumps(result, sort_keys=False))
    return 0 if result["onnx_max_abs_diff"] <= 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main())
