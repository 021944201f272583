"""Training of the deep functional maps descriptor network over a collection.

Unsupervised (paper 3.2.1): the only inputs are prepared meshes with their dense
geodesics.  Seeded and deterministic on CPU for a fixed number of threads:
``torch.manual_seed``, ``torch.use_deterministic_algorithms(True)`` and
``torch.set_num_threads(config.threads)`` are set for the duration of
:func:`train` and restored afterwards.  Ctrl-C (KeyboardInterrupt) or a
:class:`~.errors.CancelledError` raised by the progress callback keeps the best
weights so far, saves them if a path was given, and re-raises.
"""

from __future__ import annotations

import contextlib
import itertools
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .dfm import DFMConfig, DFMModel, MeshTensors, pair_loss, save_model
from .errors import CancelledError, MumatchError


@dataclass
class TrainResult:
    """Outcome of :func:`train`: the best model and the loss history."""

    model: DFMModel
    history: list = field(default_factory=list)  # dicts: step, loss, (val_loss)
    best_val: float = float("nan")
    best_step: int = 0
    steps: int = 0
    stopped: str = "max_steps"  # max_steps | early_stopping | time_limit
    seconds: float = 0.0


def training_pairs(n: int, spec: str, rng: np.random.Generator) -> list[tuple[int, int]]:
    """Unordered pairs of ``n`` meshes: ``"all"`` or ``"random:K"`` (K distinct pairs, seeded)."""
    every = list(itertools.combinations(range(n), 2))
    if spec == "all":
        return every
    if spec.startswith("random:"):
        try:
            k = int(spec.split(":", 1)[1])
        except ValueError:
            k = 0
        if k < 1:
            raise MumatchError(f"dfm.pairs {spec!r}: expected random:K with K a positive integer.")
        pick = rng.choice(len(every), min(k, len(every)), replace=False)
        return [every[i] for i in sorted(pick)]
    raise MumatchError(f"dfm.pairs {spec!r}: expected 'all' or 'random:K'.")


def split_meshes(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Training and validation mesh indices (no validation meshes below 5 meshes)."""
    n_val = int(round(n * val_fraction)) if n >= 5 else 0
    n_val = min(max(n_val, 2 if n_val else 0), n - 2)
    order = rng.permutation(n)
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


@contextlib.contextmanager
def _torch_state(threads: int, seed: int):
    old_threads, old_det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        torch.use_deterministic_algorithms(old_det)


def _sample(rng, n, k):
    return np.sort(rng.choice(n, min(k, n), replace=False))


def _batch_loss(net, tensors, pairs, samples, cfg):
    total = 0.0
    for (i, j), (s1, s2) in zip(pairs, samples):
        f1, f2 = net(tensors[i].desc), net(tensors[j].desc)
        total = total + pair_loss(f1, f2, tensors[i], tensors[j], s1, s2, cfg.w_lap, cfg.soft, cfg.temperature,
                                   cfg.w_bij, cfg.w_orth, cfg.ridge)
    return total / len(pairs)


def train(meshes, config: DFMConfig | None = None, descriptor_settings: dict | None = None, val_meshes=None,
          progress=None, save_path=None) -> TrainResult:
    """Train a descriptor network on prepared meshes (unsupervised).

    Parameters
    ----------
    meshes : list of PreparedMesh
        Training collection (dense geodesics needed; same descriptor settings).
    config : DFMConfig, optional
    descriptor_settings : dict, optional
        Stored with the model (see :func:`.dfm.descriptor_settings`).
    val_meshes : list of PreparedMesh, optional
        Validation meshes; default: ``config.val_fraction`` of ``meshes`` held out
        (with fewer than 5 meshes, validation uses fixed samples of the training pairs).
    progress : callable(dict), optional
        Called after every step with ``{"step", "max_steps", "loss"}`` and, after a
        validation, ``"val_loss"`` and ``"best_val"``.  May raise
        :class:`~.errors.CancelledError` to stop.
    save_path : path, optional
        Where the best model is saved (at the end, or on interruption).

    Returns
    -------
    TrainResult
    """
    cfg = config or DFMConfig()
    rng = np.random.default_rng(cfg.seed)
    meshes = list(meshes)
    if val_meshes is None:
        tr, va = split_meshes(len(meshes), cfg.val_fraction, rng)
        train_m, val_m = [meshes[i] for i in tr], [meshes[i] for i in va]
    else:
        train_m, val_m = meshes, list(val_meshes)
    if len(train_m) < 2:
        raise MumatchError("training deep functional maps needs at least 2 meshes.")
    dims = {m.descriptors.shape[1] for m in train_m + val_m}
    if len(dims) != 1:
        raise MumatchError("the meshes have different numbers of descriptors; prepare them with the same settings.")

    with _torch_state(cfg.threads, cfg.seed):
        model = DFMModel.new(dims.pop(), cfg, descriptor_settings)
        net = model.net
        tensors = [MeshTensors.from_prepared(m, cfg.k) for m in train_m]
        pairs = training_pairs(len(train_m), cfg.pairs, rng)
        if val_m:
            vt = [MeshTensors.from_prepared(m, cfg.k) for m in val_m]
            vpairs = list(itertools.combinations(range(len(vt)), 2))
        else:
            vt, vpairs = tensors, pairs
        vpairs = [vpairs[i] for i in np.sort(rng.permutation(len(vpairs))[: cfg.n_val_pairs])]
        vsamples = [(_sample(rng, len(vt[i].mass), cfg.n_samples), _sample(rng, len(vt[j].mass), cfg.n_samples))
                    for i, j in vpairs]

        def validate():
            net.eval()
            with torch.no_grad():
                return float(_batch_loss(net, vt, vpairs, vsamples, cfg))

        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        result = TrainResult(model=model)
        best_state = {k: v.clone() for k, v in net.state_dict().items()}
        result.best_val, bad, t0 = validate(), 0, time.perf_counter()
        result.history.append({"step": 0, "val_loss": result.best_val})
        queue: list = []
        try:
            for step in range(1, cfg.max_steps + 1):
                batch = []
                while len(batch) < min(cfg.batch_pairs, len(pairs)):
                    if not queue:
                        queue = [pairs[i] for i in rng.permutation(len(pairs))]
                    batch.append(queue.pop())
                samples = [(_sample(rng, len(tensors[i].mass), cfg.n_samples),
                            _sample(rng, len(tensors[j].mass), cfg.n_samples)) for i, j in batch]
                net.train()
                opt.zero_grad()
                loss = _batch_loss(net, tensors, batch, samples, cfg)
                loss.backward()
                opt.step()
                info = {"step": step, "max_steps": cfg.max_steps, "loss": float(loss.detach())}
                result.steps = step
                if step % cfg.val_every == 0 or step == cfg.max_steps:
                    info["val_loss"] = validate()
                    if info["val_loss"] < result.best_val:
                        result.best_val, result.best_step, bad = info["val_loss"], step, 0
                        best_state = {k: v.clone() for k, v in net.state_dict().items()}
                    else:
                        bad += 1
                    info["best_val"] = result.best_val
                result.history.append(info)
                if progress is not None:
                    progress(info)
                if bad >= cfg.patience:
                    result.stopped = "early_stopping"
                    break
                if cfg.time_limit and time.perf_counter() - t0 > cfg.time_limit:
                    result.stopped = "time_limit"
                    break
        except (KeyboardInterrupt, CancelledError):
            _finish(net, best_state, model, result, save_path, t0)
            raise
        _finish(net, best_state, model, result, save_path, t0)
    return result


def _finish(net, best_state, model, result, save_path, t0):
    net.load_state_dict(best_state)
    net.eval()
    result.seconds = time.perf_counter() - t0
    if save_path is not None:
        save_model(save_path, model)
