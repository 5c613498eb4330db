"""The 13-(5-4-3)-1 correction-filter network with SAE pre-training (paper III.A, Fig. 2, Table 3).

- Preprocessing (III.A): PCA then normalisation, both fitted on the training split only. PCA is a
  full 13x13 rotation (the one-hot blocks make one direction constant), and one common scale
  normalises the scores (see `fit_pca`). Targets
  are 0/1 labels (1 = meant), already normalised to [0, 1]. The preprocessing is a fixed layer
  of the torch module, so the ONNX export carries it inside the graph.
- Network: fully connected 13 -> 5 -> 4 -> 3 -> 1, tanh hidden units, sigmoid output =
  P(the press was meant).
- Training: stacked-autoencoder layer-wise pre-training (each hidden layer learns to reconstruct
  its input, tied to nothing), then fine-tuning of the whole stack with binary cross-entropy,
  Adam, mini-batches, at most `max_epochs` = 200 (III.A). Weight decay (L2) keeps the
  solution simple enough to generalise from 202 samples; the weights of the epoch with the
  lowest training loss are kept (selecting on a 43-sample validation split stopped too early:
  `fit(select_on="val")` does it).
- Key-symmetry augmentation (`key_symmetry`, on by default): each fine-tuning mini-batch
  relabels its keys by a random symmetry of the keyboard (KEY_SYMMETRIES), applied to the key
  and the next key alike. The data model's slips only know hands, neighbours and opposites
  (companion/slips.py), so such a relabelling maps a press onto one just as likely to be meant;
  with it the network learns a rule for key pairs that the 202 training samples never show
  together (the errors it removes sit at the interval boundaries of rare pairs). The inputs and
  the network are unchanged.
- Symmetrised output (`symmetric_output`, on by default): the exported probability is the
  sigmoid of the network's logit averaged over the 16 relabellings of the input (FilterNet), so
  the filter is exactly invariant under the keyboard symmetries; the augmentation alone only
  makes it nearly so, and the interval boundary of a key pair the training split rarely shows
  then sits wherever those few samples put it (lfc train --seed 0 without it called A then D
  0.363 s later meant). Training is unchanged: the plain network on augmented batches, epochs
  compared on its training loss; selecting on the symmetrised network's training loss, or
  fine-tuning the symmetrised network itself without augmentation, was no better (below).
- Hyperparameters, first compared on the validation splits only (seeds 1-20 of `lfc train`, 860
  validation samples, 4 of them uncorrected slips no filter can get right; never on test or
  fresh), without key symmetry: weight decay 1e-2 made 11 validation errors, 3e-3 9, 1e-3 14,
  0 15, 3e-2 21; a cosine learning-rate schedule (`lr_schedule`) 13, learning rate 0.02 / 0.1
  12 / 11, 30 / 200 SAE epochs 16 / 10, batches of 8 / 32 13 / 14, `label_smoothing` 0.1 / 0.2
  9 / 12: no change clear of the noise. Then on a tuning set (`training/tune.py`: 20,000
  samples drawn from the data model with its own seed TUNE_SEED, which is none of the data,
  split, fresh or network seeds of any `lfc train` seed; 122 of them uncorrected slips), the
  mean errors over the networks of seeds 1-20 (paired differences to the old defaults, ± s.e.):
  old defaults 260.6; key_symmetry 173.3 (-87 ± 27, better for 18 of 20 seeds, validation
  errors 11 -> 6); key_symmetry with weight decay 3e-3 153.1 (-108 ± 22, 19 of 20; validation
  7), with 1e-3 156.0; without key symmetry: weight decay 3e-3 256.2, learning rate 0.02 260.4,
  cosine schedule 259.1, selecting on validation loss 260.0, batches of 32 / 202 317.9 / 305.2,
  interval jitter (lognormal, sigma 0.05-0.2) 267-280, Gaussian input noise 0.02 / 0.05
  236.3 / 265.9, no decay on biases 296.4, AdamW 308.7-399.6. Adopted: key_symmetry and
  weight decay 3e-3 (augmentation already regularises, so less decay is needed). Then the
  symmetrised output, on the same tuning set (its ceiling is 122 errors): 153.1 -> 125.65 mean
  errors (better for 19 of 20 seeds), validation errors 7 -> 4 (the 4 uncorrected slips);
  averaging probabilities instead of logits 126.2; epochs selected on the symmetrised network's
  training loss 129.3 (validation 6); fine-tuning the symmetrised network without augmentation
  126.2 (validation 5). Adopted: the logit average, training as before.

Like a scikit-learn estimator: parameters in `__init__`, learned state ends in `_`, `fit` then
`predict`; seeded by `random_state`, single-threaded, deterministic.
"""
from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from companion.filter import N_FEATURES


class Preprocess(nn.Module):
    """z = ((x - mean) @ components.T) * scale: PCA then per-component normalisation (III.A)."""

    def __init__(self, mean: np.ndarray, components: np.ndarray, scale: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("components_t", torch.tensor(components.T.copy(), dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) @ self.components_t) * self.scale


class FilterNet(nn.Module):
    """Preprocess -> 13-(5-4-3)-1 fully connected, tanh hidden, sigmoid output [N, 1].

    With `symmetric`, the output is the network averaged over
    the keyboard's symmetry group: logit(x) = mean over the maps m of the 13-(5-4-3)-1 logit of x
    with its key and next key relabelled by m. Each relabelled copy of a press is one the data
    model makes just as likely to be meant (companion/slips.py), so the average is exactly
    invariant under the group, where the augmentation alone (SAEFilterClassifier.key_symmetry)
    leaves each key pair's interval boundary wherever its few samples put it. It is the same
    network, run on the 16 relabellings of each row inside the graph (a constant Gather).
    """

    def __init__(self, preprocess: Preprocess, hidden: tuple[int, ...], symmetric: bool = False) -> None:
        super().__init__()
        self.preprocess = preprocess
        sizes = (N_FEATURES, *hidden)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.out = nn.Linear(sizes[-1], 1)
        self.orbit_index: torch.Tensor | None
        if symmetric:
            self.register_buffer("orbit_index", ORBIT_INDEX.clone())
        else:
            self.orbit_index = None

    def base_logits(self, x: torch.Tensor) -> torch.Tensor:
        """The 13-(5-4-3)-1 network's logit on [..., 13] inputs -> [..., 1]."""
        h = self.preprocess(x)
        for layer in self.hidden:
            h = torch.tanh(layer(h))
        return self.out(h)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        if self.orbit_index is None:
            return self.base_logits(x)
        return self.base_logits(x[:, self.orbit_index]).mean(dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))


def fit_pca(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of the rows of X, then normalisation: (mean, components [13, 13] rows, scale [13]).

    The normalisation is one common scale, 1 / the standard deviation of the first principal
    component, for every component: it keeps PCA's geometry, so that the near-empty directions
    of rare key pairs are not blown up to unit variance (per-component whitening generalised
    worse from 202 samples). Component signs are fixed (largest entry positive): deterministic.
    """
    X = np.asarray(X, dtype=np.float64)
    mean = X.mean(axis=0)
    _, s, vt = np.linalg.svd(X - mean, full_matrices=True)
    sign = np.sign(vt[np.arange(len(vt)), np.abs(vt).argmax(axis=1)])
    vt = vt * sign[:, None]
    std0 = s[0] / np.sqrt(max(len(X) - 1, 1)) if len(s) and s[0] > 0 else 1.0
    return mean, vt, np.full(len(vt), 1.0 / std0)


def _key_symmetries() -> tuple[tuple[int, ...], ...]:
    """The 16 relabellings of the keys (as maps of positions 0..5 = UP, DOWN, W, S, A, D) that keep
    companion/slips.py's keyboard: hands, opposites (W-S, A-D, UP-DOWN) and neighbours. They are
    the group generated by swapping UP/DOWN, swapping W/S, swapping A/D and the quarter turn of
    the W A S D cluster (W->A, S->D, A->W, D->S): 8 symmetries of the square times 2."""
    generators = ((1, 0, 2, 3, 4, 5), (0, 1, 3, 2, 4, 5), (0, 1, 2, 3, 5, 4), (0, 1, 4, 5, 2, 3))
    group = {tuple(range(6))}
    while True:
        grown = group | {tuple(g[i] for i in p) for p in group for g in generators}
        if grown == group:
            return tuple(sorted(group))
        group = grown


KEY_SYMMETRIES = _key_symmetries()
"""Keyboard symmetries used by `SAEFilterClassifier(key_symmetry=True)`; the identity first."""

ORBIT_INDEX = torch.tensor([[*m, *(6 + i for i in m), 12] for m in KEY_SYMMETRIES], dtype=torch.long)
"""[16, 13]: row m gathers a feature row's columns into its relabelling by KEY_SYMMETRIES[m]
(the key block and the next-key block alike, the interval kept)."""

LR_SCHEDULES = ("constant", "cosine")
"""Fine-tuning learning rate per epoch: constant, or cosine-annealed from learning_rate to 0."""


class SAEFilterClassifier:
    """The paper's correction filter as an estimator: fit(X, y) on [N, 13] features, y 1 = meant."""

    def __init__(self, hidden: tuple[int, ...] = (5, 4, 3), pretrain: bool = True, pretrain_epochs: int = 100,
                 max_epochs: int = 200, learning_rate: float = 0.05, pretrain_learning_rate: float = 0.01,
                 batch_size: int = 16, weight_decay: float = 3e-3, lr_schedule: str = "constant",
                 label_smoothing: float = 0.0, key_symmetry: bool = True, symmetric_output: bool = True,
                 random_state: int = 0) -> None:
        if max_epochs > 200:
            raise ValueError(f"max_epochs must be <= 200 (paper III.A), got {max_epochs}")
        if not 0.0 <= label_smoothing < 0.5:
            raise ValueError(f"label_smoothing must be in [0, 0.5), got {label_smoothing!r}")
        if lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
        self.hidden = tuple(hidden)
        self.pretrain = pretrain
        self.pretrain_epochs = pretrain_epochs
        self.max_epochs = max_epochs
        self.learning_rate = learning_rate
        self.pretrain_learning_rate = pretrain_learning_rate
        self.batch_size = batch_size
        self.weight_decay = weight_decay
        self.lr_schedule = lr_schedule
        self.label_smoothing = label_smoothing
        self.key_symmetry = key_symmetry
        self.symmetric_output = symmetric_output
        self.random_state = random_state

    # -- fitting -----------------------------------------------------------------------------
    def _batches(self, n: int, gen: torch.Generator):
        perm = torch.randperm(n, generator=gen)
        return [perm[i:i + self.batch_size] for i in range(0, n, self.batch_size)]

    def _relabel_keys(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """x [B, 13] with each row's key and next key relabelled by one random KEY_SYMMETRIES map."""
        return torch.gather(x, 1, ORBIT_INDEX[torch.randint(len(ORBIT_INDEX), (len(x),), generator=gen)])

    def _pretrain(self, Z: torch.Tensor, gen: torch.Generator) -> list[list[float]]:
        """Stacked-autoencoder layer-wise pre-training of the hidden layers; loss curves per layer."""
        curves = []
        h = Z
        for layer in self.net_.hidden:
            decoder = nn.Linear(layer.out_features, layer.in_features)
            params = list(layer.parameters()) + list(decoder.parameters())
            opt = torch.optim.Adam(params, lr=self.pretrain_learning_rate)
            curve = []
            for _ in range(self.pretrain_epochs):
                for idx in self._batches(len(h), gen):
                    opt.zero_grad()
                    loss = nn.functional.mse_loss(decoder(torch.tanh(layer(h[idx]))), h[idx])
                    loss.backward()
                    opt.step()
                with torch.no_grad():
                    curve.append(float(nn.functional.mse_loss(decoder(torch.tanh(layer(h))), h)))
            curves.append(curve)
            with torch.no_grad():
                h = torch.tanh(layer(h))
        return curves

    def fit(self, X: np.ndarray, y: np.ndarray, eval_sets: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
            select_on: str | None = None) -> "SAEFilterClassifier":
        """Fit PCA/normalisation and the network on (X, y); eval_sets are only scored per epoch.

        The epoch with the lowest loss on eval_sets[select_on] is kept (if given).
        """
        X, y = _check_xy(X, y)
        eval_sets = {k: _check_xy(*v) for k, v in (eval_sets or {}).items()}
        torch.set_num_threads(1)
        torch.manual_seed(self.random_state)
        gen = torch.Generator().manual_seed(self.random_state)
        self.pca_mean_, self.pca_components_, self.scale_ = fit_pca(X)
        self.net_ = FilterNet(Preprocess(self.pca_mean_, self.pca_components_, self.scale_), self.hidden,
                             self.symmetric_output)
        xt, yt = torch.from_numpy(X), torch.from_numpy(y)[:, None]
        evals = {k: (torch.from_numpy(a), torch.from_numpy(b)[:, None]) for k, (a, b) in eval_sets.items()}
        self.pretrain_history_ = []
        if self.pretrain:
            with torch.no_grad():
                z = self.net_.preprocess(xt)
            self.pretrain_history_ = self._pretrain(z, gen)
        opt = torch.optim.Adam(self.net_.parameters(), lr=self.learning_rate, weight_decay=self.weight_decay)
        sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=self.max_epochs)
                 if self.lr_schedule == "cosine" else None)
        bce = nn.functional.binary_cross_entropy_with_logits
        self.history_ = {"train": [], **{k: [] for k in evals}}
        self.mse_history_ = {"train": [], **{k: [] for k in evals}}
        best, best_state, self.best_epoch_ = np.inf, None, 0
        # Fine-tuning targets 0/1 pulled towards 1/2 by label_smoothing: a few training labels are
        # unlearnable (uncorrected slips, training/dataset.py), and smoothing bounds their pull.
        yt_fit = yt * (1.0 - self.label_smoothing) + 0.5 * self.label_smoothing
        # The network the fine-tuning loss trains: with key-symmetry augmentation the plain
        # 13-(5-4-3)-1 network on relabelled batches, else the exported one (symmetrised when
        # symmetric_output). Epochs are compared on its loss over the training split, as given.
        fwd = self.net_.base_logits if self.key_symmetry else self.net_.logits
        for epoch in range(1, self.max_epochs + 1):
            self.net_.train()
            for idx in self._batches(len(xt), gen):
                opt.zero_grad()
                xb = self._relabel_keys(xt[idx], gen) if self.key_symmetry else xt[idx]
                bce(fwd(xb), yt_fit[idx]).backward()
                opt.step()
            if sched is not None:
                sched.step()
            self.net_.eval()
            with torch.no_grad():
                for name, (a, b) in {"train": (xt, yt), **evals}.items():
                    logits = self.net_.logits(a)
                    self.history_[name].append(float(bce(logits, b)))
                    self.mse_history_[name].append(float(((torch.sigmoid(logits) - b) ** 2).mean()))
                score = self.history_[select_on][-1] if select_on in evals else float(bce(fwd(xt), yt))
            if score < best - 1e-7:
                best, best_state, self.best_epoch_ = score, copy.deepcopy(self.net_.state_dict()), epoch
        if best_state is not None:
            self.net_.load_state_dict(best_state)
        self.net_.eval()
        self.n_epochs_ = self.max_epochs
        return self

    # -- prediction --------------------------------------------------------------------------
    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """[N, 13] -> [N] P(meant)."""
        with torch.no_grad():
            return self.net_(torch.from_numpy(np.ascontiguousarray(X, dtype=np.float32))).numpy().reshape(-1)

    def predict(self, X: np.ndarray, threshold: float = 0.5) -> np.ndarray:
        """[N, 13] -> [N] bool, True = meant."""
        return self.predict_proba(X) >= threshold


def _check_xy(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = np.ascontiguousarray(X, dtype=np.float32)
    y = np.ascontiguousarray(y, dtype=np.float32).reshape(-1)
    if X.ndim != 2 or X.shape[1] != N_FEATURES or len(X) != len(y):
        raise ValueError(f"need X [N, {N_FEATURES}] and y [N], got {X.shape} and {y.shape}")
    if not np.all(np.isfinite(X)) or not np.all((y == 0) | (y == 1)):
        raise ValueError("X must be finite and y must be 0/1 labels")
    return X, y
