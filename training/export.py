"""Export the trained correction filter to one ONNX file the companion runs (paper III.A).

The graph holds the PCA and normalisation (training/model.py `Preprocess`), the 13-(5-4-3)-1
network, its average over the 16 key relabellings (a constant Gather, then a mean of the logits:
training/model.py `FilterNet`) and the sigmoid: input `features` float32 [N, 13], output `probability` float32 [N, 1]
(P(meant)), dynamic batch axis, opset 17, no external data. Metadata (checked by
companion/filter.py at load): `lfc_filter_version`, `lfc_feature_layout`, `lfc_interval_cap_s`.
"""
from __future__ import annotations

import io
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from companion.filter import (FEATURE_LAYOUT, FILTER_VERSION, INPUT_NAME, INTERVAL_CAP_S, META_CAP, META_LAYOUT,
                              META_VERSION, N_FEATURES, OUTPUT_NAME, CorrectionFilter)

OPSET = 17


def to_onnx_bytes(net: torch.nn.Module, cap_s: float = INTERVAL_CAP_S, extra_meta: dict[str, str] | None = None) -> bytes:
    """The serialised ONNX model of `net` (a training.model.FilterNet in eval mode) with metadata."""
    net = net.eval()
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # dynamo=False is the decided exporter
        torch.onnx.export(net, (torch.zeros(1, N_FEATURES),), buf, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                          dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}}, opset_version=OPSET,
                          dynamo=False, external_data=False, do_constant_folding=True)
    model = onnx.load_from_string(buf.getvalue())
    meta = {META_VERSION: FILTER_VERSION, META_LAYOUT: FEATURE_LAYOUT, META_CAP: repr(float(cap_s)), **(extra_meta or {})}
    del model.metadata_props[:]
    for k, v in sorted(meta.items()):
        model.metadata_props.add(key=k, value=str(v))
    model.producer_name = "lfc training.export"
    model.doc_string = "lfc correction filter (paper III.A): P(the key press was meant | key, next key, interval)"
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()


def write_onnx(net: torch.nn.Module, path: str | Path, cap_s: float = INTERVAL_CAP_S,
               extra_meta: dict[str, str] | None = None) -> Path:
    """Write the model atomically (temp file + rename), so a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = to_onnx_bytes(net, cap_s, extra_meta)
    # a short temporary name: the target's own may already be as long as the file system allows
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".lfc-filter-", suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(blob)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path


def parity(net: torch.nn.Module, path: str | Path, X: np.ndarray) -> float:
    """Max |torch - onnxruntime| of the probabilities on X, loading the file as the companion does."""
    filt = CorrectionFilter.load(path)
    with torch.no_grad():
        ref = net.eval()(torch.from_numpy(np.ascontiguousarray(X, dtype=np.float32))).numpy().reshape(-1)
    return float(np.max(np.abs(ref - filt.predict_proba(X)))) if len(X) else 0.0
