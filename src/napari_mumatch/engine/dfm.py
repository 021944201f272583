"""Unsupervised deep functional maps (paper section 3.2.1, after Halimi et al. 2019).

A small residual network acts on every vertex's signature vector (HKS then WKS)
and is trained without annotations so that the functional maps computed from
its outputs (eq. 5) give soft correspondences of low geodesic distortion.

* :class:`DescriptorNet` : 7-layer residual MLP, per vertex.
* :func:`functional_map` : eq. 5 solved row by row with ``torch.linalg.solve``
  (differentiable; the same normalisations as
  :func:`.functional_map.fmap_least_squares`).
* :func:`soft_map`, :func:`distortion_loss`, :func:`pair_loss` : the unsupervised
  loss ``|| P G1 P^T / mu1 - G2 / mu2 ||^2`` on subsampled vertices.
* :class:`DFMModel` : a trained network with its settings; :meth:`DFMModel.transform`
  turns a prepared mesh's descriptors into learned ones (numpy in, numpy out).
* :func:`save_model` / :func:`load_model` : a torch file read with
  ``weights_only=True`` (no pickle code execution).

torch is imported by this module only; the rest of the engine works without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_path
from .config import DFMConfig  # noqa: F401  (re-exported: the section lives in config.py)
from .errors import MumatchError

FORMAT = "napari-mumatch-dfm"
VERSION = 1


def descriptor_settings(config) -> dict:
    """The settings a model's input descriptors depend on (from an engine :class:`~.config.Config`)."""
    return dict(config.to_dict()["descriptors"])


# --------------------------------------------------------------------------- network


class DescriptorNet(torch.nn.Module):
    """Per-vertex residual MLP: ``n_layers - 1`` blocks ``h + relu(W h + b)``, then a linear map to ``d_out``.

    The last layer starts as the identity (when ``d_out == d_in``) and the residual
    branches small, so an untrained network returns (almost) its input.
    """

    def __init__(self, d_in: int, d_out: int = 0, n_layers: int = 7):
        super().__init__()
        d_out = d_out or d_in
        self.d_in, self.d_out = d_in, d_out
        self.blocks = torch.nn.ModuleList(torch.nn.Linear(d_in, d_in) for _ in range(n_layers - 1))
        self.out = torch.nn.Linear(d_in, d_out)
        with torch.no_grad():
            for b in self.blocks:
                b.weight.mul_(0.1)
                b.bias.mul_(0.1)
            if d_out == d_in:
                self.out.weight.copy_(torch.eye(d_in))
                self.out.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for b in self.blocks:
            x = x + torch.relu(b(x))
        return self.out(x)


# --------------------------------------------------------------------------- loss


@dataclass
class MeshTensors:
    """What the loss needs about one prepared mesh, as tensors (and the geodesics as numpy)."""

    desc: torch.Tensor  # (N, d)
    phi: torch.Tensor  # (N, k), mass-orthonormal
    mass: torch.Tensor  # (N,)
    evals: torch.Tensor  # (k,)
    geodesics: np.ndarray  # (N, N), divided by the mean geodesic distance
    area: float

    @classmethod
    def from_prepared(cls, prepared, k: int, dtype=torch.float32) -> "MeshTensors":
        if prepared.geodesics is None:
            raise MumatchError(f"{prepared.name}: training needs dense geodesics; prepare it with fewer vertices "
                               "or raise geodesics.dense_max_vertices.")
        if prepared.evecs.shape[1] < k:
            raise MumatchError(f"{prepared.name}: has {prepared.evecs.shape[1]} eigenpairs but the loss needs k={k}; "
                               "lower dfm.k or compute more eigenpairs.")
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
        return cls(t(prepared.descriptors), t(prepared.evecs[:, :k]), t(prepared.mass), t(prepared.evals[:k]),
                   np.asarray(prepared.geodesics, dtype=np.float64 if dtype == torch.float64 else np.float32)
                   / prepared.mean_geodesic, float(prepared.mass.sum()))


def functional_map(feat1, feat2, m1: MeshTensors, m2: MeshTensors, w_lap: float = 1e-2,
                   ridge: float = 0.0) -> torch.Tensor:
    """Differentiable eq. 5: ``C`` (k x k) mapping coefficients on shape 1 to shape 2.

    Same energy as :func:`.functional_map.fmap_least_squares` (descriptors scaled
    to unit ``L2(M)`` norm, descriptor term divided by ``||A||_F^2``, eigenvalue
    differences divided by the largest eigenvalue), one ridge system per row, plus
    ``ridge ||C||^2`` (0 = eq. 5 exactly; training uses a little, because the
    systems are nearly singular where eigenvalues nearly coincide and C then explodes).
    """
    def coefs(f, m):
        f = f / torch.sqrt((m.mass[:, None] * f * f).sum(0)).clamp_min(1e-12)
        return m.phi.T @ (m.mass[:, None] * f)  # (k, d)

    a, b = coefs(feat1, m1), coefs(feat2, m2)
    scale = 1.0 / (a * a).sum().clamp_min(1e-12)
    ev1, ev2 = m1.evals, m2.evals
    pen = w_lap * ((ev2[:, None] - ev1[None, :]) / torch.maximum(ev1.max(), ev2.max()).clamp_min(1e-12)) ** 2
    lhs = scale * (a @ a.T)[None] + torch.diag_embed(pen + ridge)  # (k, k, k): the system of row i
    rhs = scale * (b @ a.T)  # (k, k): right-hand side of row i
    return torch.linalg.solve(lhs, rhs[..., None])[..., 0]


def soft_map(C, m1: MeshTensors, m2: MeshTensors, idx1, idx2, soft: str = "softmax", temperature: float = 0.01):
    """Soft pull-back correspondence ``P`` (len(idx2) x len(idx1)): row j on shape 2 is a distribution on shape 1.

    ``spectral`` follows paper eqs. 12-13: ``Q = (Phi2 C) Phi1^T`` (the delta at j
    mapped back to shape 1), ``P = Q^2`` row-normalised.  ``softmax`` uses the
    distances between the area-normalised embeddings ``sqrt(A2) Phi2 C`` and
    ``sqrt(A1) Phi1`` with temperature ``temperature * k``.
    """
    e2 = m2.phi[idx2] @ C
    e1 = m1.phi[idx1]
    if soft == "spectral":
        q2 = (e2 @ e1.T) ** 2
        return q2 / q2.sum(1, keepdim=True).clamp_min(1e-12)
    e2, e1 = e2 * m2.area**0.5, e1 * m1.area**0.5
    d2 = (e2 * e2).sum(1)[:, None] + (e1 * e1).sum(1)[None, :] - 2 * e2 @ e1.T
    return torch.softmax(-d2 / (temperature * C.shape[0]), dim=1)


def distortion_loss(P, g1, g2) -> torch.Tensor:
    """Mean squared geodesic distortion ``|| P G1 P^T - G2 ||^2 / n^2`` (geodesics already normalised)."""
    return ((P @ g1 @ P.T - g2) ** 2).mean()


def structure_loss(c12, c21, w_bij: float = 1.0, w_orth: float = 1.0) -> torch.Tensor:
    """Smooth penalties on the two maps of a pair (Roufosse et al. 2019): bijectivity and orthogonality, / k."""
    eye = torch.eye(c12.shape[0], dtype=c12.dtype)
    sq = lambda m: ((m - eye) ** 2).sum()  # noqa: E731
    bij = sq(c12 @ c21) + sq(c21 @ c12)
    orth = sq(c12.T @ c12) + sq(c21.T @ c21)
    return (w_bij * bij + w_orth * orth) / (2 * c12.shape[0])


def pair_loss(feat1, feat2, m1: MeshTensors, m2: MeshTensors, idx1, idx2, w_lap=1e-2, soft="softmax",
              temperature=0.01, w_bij=0.0, w_orth=0.0, ridge=0.0) -> torch.Tensor:
    """Unsupervised loss of one pair: geodesic distortion of both soft maps (averaged) + :func:`structure_loss`.

    Parameters
    ----------
    feat1, feat2 : (N1, d), (N2, d) tensors of learned descriptors.
    m1, m2 : MeshTensors
    idx1, idx2 : int arrays of sampled vertices on each shape.
    """
    g1 = torch.as_tensor(m1.geodesics[np.ix_(idx1, idx1)], dtype=feat1.dtype)
    g2 = torch.as_tensor(m2.geodesics[np.ix_(idx2, idx2)], dtype=feat1.dtype)
    c12 = functional_map(feat1, feat2, m1, m2, w_lap, ridge)
    c21 = functional_map(feat2, feat1, m2, m1, w_lap, ridge)
    p21 = soft_map(c12, m1, m2, idx1, idx2, soft, temperature)  # rows on 2, distributions on 1
    p12 = soft_map(c21, m2, m1, idx2, idx1, soft, temperature)
    loss = 0.5 * (distortion_loss(p21, g1, g2) + distortion_loss(p12, g2, g1))
    if w_bij or w_orth:
        loss = loss + structure_loss(c12, c21, w_bij, w_orth)
    return loss


# --------------------------------------------------------------------------- model


class DFMModel:
    """A trained :class:`DescriptorNet` with the settings it was trained with.

    Parameters
    ----------
    net : DescriptorNet
    config : DFMConfig
    descriptor_settings : dict
        The input descriptors' settings (:func:`descriptor_settings`).
    """

    def __init__(self, net: DescriptorNet, config: DFMConfig, descriptor_settings: dict):
        self.net, self.config, self.descriptor_settings = net, config, dict(descriptor_settings)

    @classmethod
    def new(cls, d_in: int, config: DFMConfig | None = None, descriptor_settings: dict | None = None) -> "DFMModel":
        """An untrained model (weights from ``torch.manual_seed(config.seed)``)."""
        config = config or DFMConfig()
        torch.manual_seed(config.seed)
        return cls(DescriptorNet(d_in, config.d_out, config.n_layers), config, descriptor_settings or {})

    def transform(self, prepared) -> np.ndarray:
        """Learned descriptors ``(N, d_out)`` float64 of a prepared mesh (inference, no gradients)."""
        return self.transform_array(prepared.descriptors)

    def transform_array(self, descriptors: np.ndarray) -> np.ndarray:
        """Learned descriptors of an ``(N, d_in)`` descriptor array."""
        descriptors = np.asarray(descriptors)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.net.d_in:
            raise MumatchError(f"the descriptor model expects {self.net.d_in} descriptors per vertex but got "
                               f"{descriptors.shape[-1]}; prepare the meshes with the settings the model was trained with.")
        self.net.eval()
        # One thread: a few ms at N=2000, and OpenMP workers spinning on a busy
        # (shared) CPU made the default two threads ~100x slower here.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.no_grad():
                out = self.net(torch.as_tensor(descriptors, dtype=next(self.net.parameters()).dtype))
        finally:
            torch.set_num_threads(threads)
        return out.double().numpy()


def save_model(path, model: DFMModel, config_dict: dict | None = None, descriptor_settings: dict | None = None) -> Path:
    """Write a model file atomically (``torch.save`` of plain tensors and dicts).

    ``config_dict`` and ``descriptor_settings`` default to the model's own.
    """
    path = Path(path)
    config = dict(config_dict if config_dict is not None else model.config.to_dict())
    config.update(d_in=model.net.d_in, d_out=model.net.d_out, n_layers=len(model.net.blocks) + 1)
    data = {
        "format": FORMAT, "version": VERSION, "config": config,
        "descriptor_settings": dict(descriptor_settings if descriptor_settings is not None else model.descriptor_settings),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.net.state_dict().items()},
    }
    with atomic_path(path) as tmp:
        torch.save(data, tmp)
    return path


def load_model(path, expected_descriptor_settings: dict | None = None) -> DFMModel:
    """Read a model file written by :func:`save_model`.

    Raises
    ------
    MumatchError
        The file is missing, not a torch file, not a napari-mumatch model, or its
        descriptor settings differ from ``expected_descriptor_settings``.
    """
    path = Path(path)
    if not path.is_file():
        raise MumatchError(f"descriptor model {path} does not exist; train one first or check the path.")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        raise MumatchError(f"{path} is not a napari-mumatch descriptor model (not a readable torch file).") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise MumatchError(f"{path} is a torch file but not a napari-mumatch descriptor model; train one with "
                           "napari-mumatch.")
    if data.get("version", 0) > VERSION:
        raise MumatchError(f"{path} was written by a newer napari-mumatch (model version {data['version']}); "
                           "upgrade napari-mumatch.")
    stored = data["descriptor_settings"]
    if expected_descriptor_settings is not None:
        for key in sorted(set(stored) | set(expected_descriptor_settings)):
            if stored.get(key) != expected_descriptor_settings.get(key):
                raise MumatchError(
                    f"{path} was trained with descriptors.{key}={stored.get(key)!r} but the current configuration has "
                    f"{expected_descriptor_settings.get(key)!r}; set descriptors.{key}: {stored.get(key)!r} or "
                    "retrain the model.")
    cfg = data["config"]
    net = DescriptorNet(int(cfg["d_in"]), int(cfg["d_out"]), int(cfg["n_layers"]))
    try:
        net.load_state_dict(data["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise MumatchError(f"{path}: the model's weights do not match its settings ({type(exc).__name__}); "
                           "the file is damaged, retrain the model.") from None
    return DFMModel(net, DFMConfig.from_dict(cfg), stored)


def load_for_config(path, config):
    """Load a model for the current configuration; return ``prepared -> descriptors`` for :func:`.match.match`."""
    model = load_model(path, descriptor_settings(config))
    return model.transform
