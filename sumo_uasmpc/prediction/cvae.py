"""Trajectron++-style CVAE over agent-centric samples; HAICU-style with class probabilities.

Architecture (Salzmann et al. 2020, scaled down to a 2-core CPU):

* node-history encoder: LSTM over the node's state history (``features.STATE_FIELDS``,
  scaled by ``STATE_SCALE``), a validity flag and the node's class input (below);
* edge encoder: LSTM over each neighbour's history, input = node state, neighbour state minus
  node state, validity flag, the neighbour's class input; only occupied neighbour slots are
  run; the encodings are combined by additive attention keyed by the node encoding;
* x = [node encoding, attended edge encoding, current node state]; dropout on the two
  encodings (``rnn_dropout``, Trajectron++'s 1 - 0.75) while training;
* discrete latent z with K values (Trajectron++: K = 25): p(z | x) from an MLP on x,
  q(z | x, y) from x and a bidirectional LSTM over the future (training only); logits
  mean-zeroed and, while training, clipped by an annealed bound (Trajectron++);
* GRU decoder, one pass per latent value (all K in one batch), its input at every step an
  embedding of [x, z] and its initial state a function of [x, z], emitting per-step bivariate
  Gaussians over the
  **control**, bounded in physical units per class (``dynamics.ControlLimits``): (yaw rate,
  acceleration) through a unicycle for cars, trucks, buses and motorcycles, velocity through
  a single integrator for bicycles and pedestrians, integrated to position Gaussians with
  exact moments (``dynamics.py``). The dynamics and limits of a sample follow its *perceived*
  class at the current step (argmax of the class probabilities), identically for both
  variants; the true class is never an input. Trajectron++ also feeds the decoder a *sample*
  of the previous control, which makes its per-mode output a distribution over sampled paths
  (its evaluation draws samples); here each mode's controls are a deterministic function of
  (x, z), so each mode's positions are one Gaussian per step and the forecast is an exact GMM
  the planner can use as it is (feeding the previous *mean* control would add nothing the GRU
  state does not hold, and costs a Python loop over the steps);
* output: a GMM over positions per step with one component per latent value, weights p(z | x).

Class input (``ModelConfig.class_input``): ``'argmax'`` (Trajectron++-style: the one-hot of the
most likely perceived class at every history step, as Trajectron++'s per-type models and
HAICU's baselines condition on the most likely class), ``'probs'`` (HAICU-style: the perceived
probability vector) or ``'none'`` (class-blind). The two predictors differ only in this field.

Loss (Trajectron++'s): ``-(sum_t min(log sum_z q(z|x,y) N(y_t; mu_zt, Sigma_zt), log_p_max)
- beta max(KL(q || p), kl_min) + mi_weight I_p(x; z))``, the KL and the mutual information of
p averaged over the batch before the free-bits clamp, beta annealed by a sigmoid. The clamp
(Trajectron++: 6 nats, ``LOG_P_MAX``) takes the gradient away from every step already predicted
to within that density: with the covariance floor ``cov_floor`` it must lie above the floor's
largest density ``-log(2 pi cov_floor)`` (5.76 nats at 5e-4 m^2, 9.68 at 1e-5) or the model
is never asked to be sharper than the clamp allows (``TrainConfig.log_p_max``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from torch import nn

from sumo_uasmpc.prediction.dynamics import (
    CLASS_LIMITS,
    SIGMA_MIN,
    _LIMIT_FIELDS,
    bounded_controls,
    control_covariance,
    integrate_single_integrator,
    integrate_unicycle,
)
from sumo_uasmpc.prediction.features import NUM_CLASSES, STATE_DIM, TrajectoryBatch
from sumo_uasmpc.types import CLASSES

__all__ = ["LOG_P_MAX", "NLL_FLOOR", "SINGLE_INTEGRATOR_CLASSES", "STATE_SCALE", "CVAE", "ModelConfig",
           "batch_to_tensors", "class_features", "gaussian_log_pdf", "mixture_nll"]

#: Input scaling of the state fields (x, y [m], vx, vy [m/s], ax, ay [m/s^2], sin, cos).
STATE_SCALE: tuple[float, ...] = (10.0, 10.0, 5.0, 5.0, 3.0, 3.0, 1.0, 1.0)
#: Upper clamp of the per-step log-likelihood in the training loss (Trajectron++).
LOG_P_MAX: float = 6.0
#: Lower clamp of the per-step mixture log-density in the validation NLL (as metrics.nll).
NLL_FLOOR: float = -20.0
#: Classes integrated with the single integrator; all others use the unicycle.
SINGLE_INTEGRATOR_CLASSES: frozenset[str] = frozenset({"pedestrian", "bicycle"})

ClassInput = Literal["argmax", "probs", "none"]


def _default_limits() -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(getattr(CLASS_LIMITS[c], f)) for f in _LIMIT_FIELDS) for c in CLASSES)


@dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters of :class:`CVAE` (stored in checkpoints; their schema is hashed).

    future_steps: T; future_dt [s]; class_input: 'argmax' (trajectron) | 'probs' (haicu) |
    'none'; hist_len: L; hist_dt [s]; max_neighbours: M; latent_k: K; *_hidden: layer widths;
    dec_input: width of the decoder's per-step input embedding; cov_floor [m^2]: added to
    every position covariance (keeps them SPD); rnn_dropout /
    mlp_dropout: dropout on the encodings / the p(z|x) hidden layer while training;
    control_limits: per class (``CLASSES`` order) the 7 bounds of ``dynamics.ControlLimits``
    (omega_max, sigma_omega_max [rad/s], a_min, a_max, sigma_a_max [m/s^2], dv_max,
    sigma_v_max [m/s]); control_sigma_min: the smallest standard deviation of every control
    (rad/s, m/s^2 or m/s, ``dynamics.SIGMA_MIN``; checkpoints from before the field have 0.01).
    """

    future_steps: int
    future_dt: float
    class_input: str = "argmax"
    hist_len: int = 11
    hist_dt: float = 0.2
    num_classes: int = NUM_CLASSES
    max_neighbours: int = 8
    latent_k: int = 25
    node_hidden: int = 32
    edge_hidden: int = 32
    future_hidden: int = 32
    p_hidden: int = 32
    dec_hidden: int = 32
    dec_input: int = 16
    cov_floor: float = 5e-4
    rnn_dropout: float = 0.25
    mlp_dropout: float = 0.1
    control_limits: tuple[tuple[float, ...], ...] = field(default_factory=_default_limits)
    control_sigma_min: float = SIGMA_MIN

    def __post_init__(self) -> None:
        if self.future_steps < 1 or not self.future_dt > 0:
            raise ValueError("ModelConfig: future_steps must be >= 1 and future_dt > 0")
        if self.latent_k < 1 or self.cov_floor <= 0:
            raise ValueError("ModelConfig: latent_k must be >= 1 and cov_floor > 0")
        if self.class_input not in ("argmax", "probs", "none"):
            raise ValueError(f"ModelConfig.class_input must be 'argmax', 'probs' or 'none', got {self.class_input!r}")
        if not (0 <= self.rnn_dropout < 1 and 0 <= self.mlp_dropout < 1):
            raise ValueError("ModelConfig: dropout probabilities must be in [0, 1)")
        limits = tuple(tuple(float(v) for v in row) for row in self.control_limits)  # lists from a checkpoint
        if len(limits) != self.num_classes or any(len(r) != len(_LIMIT_FIELDS) for r in limits):
            raise ValueError(f"ModelConfig.control_limits: expected {self.num_classes} rows of {len(_LIMIT_FIELDS)}")
        object.__setattr__(self, "control_limits", limits)
        sigma_cols = [i for i, f in enumerate(_LIMIT_FIELDS) if f.startswith("sigma_")]
        if not 0 < self.control_sigma_min < min(r[i] for r in limits for i in sigma_cols):
            raise ValueError("ModelConfig.control_sigma_min must be > 0 and below every sigma bound of "
                             f"control_limits, got {self.control_sigma_min}")

    @staticmethod
    def for_data(batch: TrajectoryBatch, class_input: str, **overrides) -> "ModelConfig":
        """A config matching ``batch``'s shapes and future dt, with optional overrides."""
        return ModelConfig(
            future_steps=batch.future_steps, future_dt=batch.future_dt, class_input=class_input,
            hist_len=batch.node_hist.shape[1], hist_dt=batch.hist_dt,
            max_neighbours=batch.nbr_hist.shape[1], **overrides,
        )

    def check_batch(self, batch: TrajectoryBatch) -> None:
        """ValueError unless ``batch`` has this config's shapes and time steps."""
        want = (self.hist_len, self.max_neighbours, self.future_steps, self.hist_dt, self.future_dt)
        got = (batch.node_hist.shape[1], batch.nbr_hist.shape[1], batch.future_steps, batch.hist_dt, batch.future_dt)
        names = ("hist_len", "max_neighbours", "future_steps", "hist_dt", "future_dt")
        bad = [f"{n}: model {w} vs data {g}" for n, w, g in zip(names, want, got)
               if not math.isclose(float(w), float(g), rel_tol=0, abs_tol=1e-9)]
        if bad:
            raise ValueError("data does not match the model config (" + "; ".join(bad) + ")")


def batch_to_tensors(batch: TrajectoryBatch, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The model inputs of ``batch`` as tensors (float32, bool masks)."""
    names = ("node_hist", "node_probs", "node_valid", "nbr_hist", "nbr_probs", "nbr_valid", "future", "future_valid")
    return {n: torch.from_numpy(getattr(batch, n)).to(device) for n in names}


def class_features(probs: torch.Tensor, valid: torch.Tensor, mode: str) -> torch.Tensor:
    """The class input of each history step: probs (..., C) and valid (...) -> (..., C)
    ('probs': the vector itself; 'argmax': the one-hot of its most likely class, zeros where
    not observed; 'none': an empty (..., 0) tensor)."""
    if mode == "probs":
        return probs
    if mode == "none":
        return probs[..., :0]
    one_hot = torch.nn.functional.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs.dtype)
    return one_hot * valid.unsqueeze(-1).to(probs.dtype)


def gaussian_log_pdf(y: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """Bivariate normal log-density of y (..., 2) under N(mean (..., 2), cov (..., 2, 2)) -> (...)."""
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = a * d - b * b
    dx, dy = y[..., 0] - mean[..., 0], y[..., 1] - mean[..., 1]
    maha = (d * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
    return -0.5 * maha - 0.5 * torch.log(det) - math.log(2.0 * math.pi)


def _mean_zero(logits: torch.Tensor, clip: float | None) -> torch.Tensor:
    """Trajectron++'s latent logits: mean-zeroed, clipped to [-clip, clip] while training."""
    logits = logits - logits.mean(-1, keepdim=True)
    return logits if clip is None else logits.clamp(-clip, clip)


class CVAE(nn.Module):
    """The predictor network (see the module docstring). All tensors in agent frames."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = 0 if cfg.class_input == "none" else cfg.num_classes
        k, h = cfg.latent_k, cfg.dec_hidden
        self.register_buffer("state_scale", torch.tensor(STATE_SCALE, dtype=torch.float32), persistent=False)
        si = torch.tensor([CLASSES[i] in SINGLE_INTEGRATOR_CLASSES for i in range(cfg.num_classes)])
        self.register_buffer("si_class", si, persistent=False)
        self.register_buffer("limits", torch.tensor(cfg.control_limits, dtype=torch.float32), persistent=False)
        self.node_lstm = nn.LSTM(STATE_DIM + 1 + c, cfg.node_hidden, batch_first=True)
        self.edge_lstm = nn.LSTM(2 * STATE_DIM + 1 + c, cfg.edge_hidden, batch_first=True)
        self.att_q = nn.Linear(cfg.node_hidden, cfg.edge_hidden, bias=False)
        self.att_k = nn.Linear(cfg.edge_hidden, cfg.edge_hidden)
        self.att_v = nn.Linear(cfg.edge_hidden, 1, bias=False)
        x_dim = cfg.node_hidden + cfg.edge_hidden + STATE_DIM
        self.p_z = nn.Sequential(nn.Linear(x_dim, cfg.p_hidden), nn.ReLU(), nn.Dropout(cfg.mlp_dropout),
                                 nn.Linear(cfg.p_hidden, k))
        self.future_lstm = nn.LSTM(3, cfg.future_hidden, batch_first=True, bidirectional=True)
        self.q_z = nn.Linear(x_dim + 2 * cfg.future_hidden, k)
        self.drop = nn.Dropout(cfg.rnn_dropout)
        # decoder: h0 = tanh(W0 x + E0[z]); the GRU's input at every step e = tanh(W1 x + E1[z])
        self.dec_h0_x = nn.Linear(x_dim, h)
        self.dec_h0_z = nn.Parameter(torch.zeros(k, h))
        self.dec_in_x = nn.Linear(x_dim, cfg.dec_input)
        self.dec_in_z = nn.Parameter(torch.zeros(k, cfg.dec_input))
        self.dec_gru = nn.GRU(cfg.dec_input, h, batch_first=True)
        self.dec_out = nn.Linear(h, 5)
        nn.init.normal_(self.dec_h0_z, std=0.5)  # distinct latent values from the start
        nn.init.normal_(self.dec_in_z, std=0.5)
        nn.init.zeros_(self.dec_out.weight)  # untrained: keep the current velocity, half the largest noise
        nn.init.zeros_(self.dec_out.bias)

    # ------------------------------------------------------------------ encoder

    def encode(self, t: dict[str, torch.Tensor]) -> torch.Tensor:
        """x (B, x_dim) from the history fields of a tensor dict (see :func:`batch_to_tensors`)."""
        mode = self.cfg.class_input
        node = t["node_hist"] / self.state_scale  # (B, L, D)
        nval = t["node_valid"]
        parts = [node, nval.unsqueeze(-1).float(), class_features(t["node_probs"], nval, mode)]
        _, (h, _) = self.node_lstm(torch.cat(parts, -1))
        h_node = self.drop(h[-1])  # (B, Hn)

        b, m, l, _ = t["nbr_hist"].shape
        ctx = h_node.new_zeros(b, self.cfg.edge_hidden)
        present = t["nbr_valid"][..., -1]  # (B, M): a neighbour now
        occupied = t["nbr_valid"].any(-1).reshape(-1)  # (B M,) slots with any observed step
        if m > 0 and bool(present.any()):
            rows = torch.nonzero(occupied).squeeze(-1)
            nbr = t["nbr_hist"].reshape(b * m, l, -1)[rows] / self.state_scale
            ev = t["nbr_valid"].reshape(b * m, l)[rows]
            node_r = node.repeat_interleave(m, 0)[rows]
            evf = ev.unsqueeze(-1).float()
            cls = class_features(t["nbr_probs"].reshape(b * m, l, -1)[rows], ev, mode)
            _, (he, _) = self.edge_lstm(torch.cat([node_r, (nbr - node_r) * evf, evf, cls], -1))
            h_edge = he.new_zeros(b * m, self.cfg.edge_hidden).index_copy(0, rows, he[-1]).reshape(b, m, -1)
            score = self.att_v(torch.tanh(self.att_q(h_node).unsqueeze(1) + self.att_k(h_edge))).squeeze(-1)
            score = score.masked_fill(~present, float("-inf"))
            w = torch.softmax(score, -1).nan_to_num(0.0)  # a node without neighbours -> zeros
            ctx = self.drop((w.unsqueeze(-1) * h_edge).sum(1))
        return torch.cat([h_node, ctx, node[:, -1]], -1)

    def p_logits(self, x: torch.Tensor, clip: float | None = None) -> torch.Tensor:
        """Logits (B, K) of p(z | x), mean-zeroed (and clipped to +-clip)."""
        return _mean_zero(self.p_z(x), clip)

    def q_logits(self, x: torch.Tensor, t: dict[str, torch.Tensor], clip: float | None = None) -> torch.Tensor:
        """Logits (B, K) of q(z | x, y) from the future positions."""
        fv = t["future_valid"].unsqueeze(-1).float()
        y = torch.cat([t["future"] / self.state_scale[0] * fv, fv], -1)  # (B, T, 3)
        _, (h, _) = self.future_lstm(y)
        return _mean_zero(self.q_z(torch.cat([x, self.drop(h[0]), self.drop(h[1])], -1)), clip)

    # ------------------------------------------------------------------ decoder

    def decode_raw(self, x: torch.Tensor, z_index: torch.Tensor | None = None) -> torch.Tensor:
        """The decoder's unconstrained per-step outputs (B, M, T, 5): (control mean 1, 2, control
        sigma 1, 2, correlation), before the class bounds, for every latent value (M = K) or for
        the values ``z_index`` (B, M) of each sample (rows are independent, so decoding a subset
        gives exactly those rows of the full decoding)."""
        cfg = self.cfg
        b, steps, hd = x.shape[0], cfg.future_steps, cfg.dec_hidden
        if z_index is None:
            h0_z, in_z = self.dec_h0_z.unsqueeze(0), self.dec_in_z.unsqueeze(0)  # (1, K, .)
        else:
            h0_z, in_z = self.dec_h0_z[z_index], self.dec_in_z[z_index]  # (B, M, .)
        h0 = torch.tanh(self.dec_h0_x(x).unsqueeze(1) + h0_z)
        m = h0.shape[1]
        e = torch.tanh(self.dec_in_x(x).unsqueeze(1) + in_z).reshape(b * m, 1, -1)
        y, _ = self.dec_gru(e.expand(b * m, steps, e.shape[-1]), h0.reshape(1, b * m, hd))  # one fused call
        return self.dec_out(y).reshape(b, m, steps, 5)

    def controls(self, o, t: dict[str, torch.Tensor]) -> dict:
        """Control Gaussians of raw outputs o (B, K, T, 5), bounded by each sample's perceived
        class: ``uni_rows`` (Bu,) samples on the unicycle with ``mu_u`` (Bu, K, T, 2) (omega
        [rad/s], a [m/s^2]), ``cov_u`` (Bu, K, T, 2, 2), initial heading ``phi0`` and speed
        ``v0`` (Bu, K); ``si_rows`` (Bs,) samples on the single integrator with velocity
        ``mu_si`` (Bs, K, T, 2) [m/s] and ``cov_si`` (Bs, K, T, 2, 2) (a group's tensors are
        absent when it has no sample). ``o`` a tensor: tensors out (training); a float64
        numpy array: numpy arrays out (:meth:`decode_numpy`), the same formulas."""
        numpy = isinstance(o, np.ndarray)
        xp = np if numpy else torch
        k = o.shape[1]
        last, probs_now = t["node_hist"][:, -1], t["node_probs"][:, -1]  # (B, D) unscaled, (B, C)
        si_class, limits = self.si_class, self.limits
        if numpy:
            last, probs_now = last.double().cpu().numpy(), probs_now.cpu().numpy()
            si_class, limits = si_class.cpu().numpy(), limits.double().cpu().numpy()
        cls = probs_now.argmax(-1)  # (B,) perceived class now
        si = si_class[cls]
        lim = limits[cls]  # (B, 7)
        rho = 0.95 * xp.tanh(o[..., 4])
        if numpy:
            uni_rows, si_rows = np.flatnonzero(~si), np.flatnonzero(si)
        else:
            uni_rows, si_rows = torch.nonzero(~si).squeeze(-1), torch.nonzero(si).squeeze(-1)
        out = {"uni_rows": uni_rows, "si_rows": si_rows}
        if len(uni_rows):
            mu, sig = bounded_controls(o[uni_rows][..., :4], lim[uni_rows][:, None], unicycle=True,
                                       sigma_min=self.cfg.control_sigma_min)
            lu = last[uni_rows]
            if numpy:
                phi0, v0 = np.arctan2(lu[:, 6], lu[:, 7]), np.hypot(lu[:, 2], lu[:, 3])
                phi0, v0 = (np.broadcast_to(a[:, None], (len(a), k)) for a in (phi0, v0))
            else:
                phi0 = torch.atan2(lu[:, 6], lu[:, 7]).unsqueeze(1).expand(-1, k)
                v0 = torch.linalg.vector_norm(lu[:, 2:4], dim=-1).unsqueeze(1).expand(-1, k)
            out.update(mu_u=mu, cov_u=control_covariance(sig, rho[uni_rows]), phi0=phi0, v0=v0)
        if len(si_rows):
            dv, sig_s = bounded_controls(o[si_rows][..., :4], lim[si_rows][:, None], unicycle=False,
                                          sigma_min=self.cfg.control_sigma_min)
            out.update(mu_si=last[si_rows, 2:4][:, None, None, :] + dv,  # residual on the current velocity
                       cov_si=control_covariance(sig_s, rho[si_rows]))
        return out

    def decode(self, x: torch.Tensor, t: dict[str, torch.Tensor],
               z_index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Position GMM components for every latent value (or those of ``z_index`` (B, M)):
        means (B, M, T, 2) [m] and covs (B, M, T, 2, 2) [m^2] in the agent frame."""
        cfg = self.cfg
        o = self.decode_raw(x, z_index)
        c = self.controls(o, t)
        b, k, steps = o.shape[:3]
        means = o.new_zeros(b, k, steps, 2)
        covs = o.new_zeros(b, k, steps, 2, 2)
        if len(c["uni_rows"]):
            m_u, c_u = integrate_unicycle(c["mu_u"], c["cov_u"], c["phi0"], c["v0"], cfg.future_dt, cfg.cov_floor)
            means = means.index_copy(0, c["uni_rows"], m_u)
            covs = covs.index_copy(0, c["uni_rows"], c_u)
        if len(c["si_rows"]):
            m_s, c_s = integrate_single_integrator(c["mu_si"], c["cov_si"], cfg.future_dt, cfg.cov_floor)
            means = means.index_copy(0, c["si_rows"], m_s)
            covs = covs.index_copy(0, c["si_rows"], c_s)
        return means, 0.5 * (covs + covs.transpose(-1, -2))

    def decode_numpy(self, x: torch.Tensor, t: dict[str, torch.Tensor],
                     z_index: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`decode` for inference: the network in torch, the control bounds and the
        dynamics in float64 numpy (the same formulas; at a few agents per call numpy's
        per-operation cost is a fraction of torch's). Means (B, M, T, 2) [m], covs (B, M, T, 2, 2) [m^2], agent frame."""
        cfg = self.cfg
        o = self.decode_raw(x, z_index)
        c = self.controls(o.double().cpu().numpy(), t)
        b, k, steps = o.shape[:3]
        means, covs = np.zeros((b, k, steps, 2)), np.zeros((b, k, steps, 2, 2))
        if len(c["uni_rows"]):
            rows = c["uni_rows"]
            means[rows], covs[rows] = integrate_unicycle(c["mu_u"], c["cov_u"], c["phi0"], c["v0"], cfg.future_dt,
                                                         cfg.cov_floor)
        if len(c["si_rows"]):
            rows = c["si_rows"]
            means[rows], covs[rows] = integrate_single_integrator(c["mu_si"], c["cov_si"], cfg.future_dt, cfg.cov_floor)
        return means, 0.5 * (covs + np.swapaxes(covs, -1, -2))

    # ------------------------------------------------------------------ API

    def forward(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The predictive GMM: log-weights log p(z | x) (B, K), means (B, K, T, 2) [m],
        covs (B, K, T, 2, 2) [m^2], agent frames."""
        x = self.encode(t)
        means, covs = self.decode(x, t)
        return torch.log_softmax(self.p_logits(x), -1), means, covs

    def losses(
        self, t: dict[str, torch.Tensor], kl_weight: float, mi_weight: float = 1.0, kl_min: float = 0.07,
        logit_clip: float | None = None, log_p_max: float = LOG_P_MAX,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss (scalar) and per-sample terms (see the module docstring; ``log_p_max``
        [nats]: the upper clamp of each step's log-likelihood).

        Returns ``(loss, {'recon': (B,), 'kl': (B,), 'mi': (), 'nll': (B,), 'nll_valid': (B,)})``
        where ``nll`` is the validation metric: -mean over valid steps of the p(z | x) mixture
        log-density, clamped below at ``NLL_FLOOR`` (as ``metrics.prediction.nll``), computed
        from the unclipped p logits.
        """
        x = self.encode(t)
        means, covs = self.decode(x, t)
        p_raw = self.p_logits(x)
        log_p = torch.log_softmax(p_raw if logit_clip is None else p_raw.clamp(-logit_clip, logit_clip), -1)
        log_q = torch.log_softmax(self.q_logits(x, t, logit_clip), -1)
        fv = t["future_valid"].float()  # (B, T)
        ll = gaussian_log_pdf(t["future"].unsqueeze(1), means, covs)  # (B, K, T)
        log_mix_q = torch.logsumexp(log_q.unsqueeze(-1) + ll, 1)  # (B, T): per step, over z under q
        recon = (log_mix_q.clamp(max=log_p_max) * fv).sum(-1)
        q = log_q.exp()
        kl = (q * (log_q - log_p)).sum(-1)  # (B,)
        p = log_p.exp()
        p_mean = p.mean(0)
        mi = -(p_mean * torch.log(p_mean + 1e-12)).sum() + (p * log_p).sum(-1).mean()  # H(E p) - E H(p)
        loss = -recon.mean() + kl_weight * kl.mean().clamp(min=kl_min) - mi_weight * mi
        nll, nvalid = mixture_nll(torch.log_softmax(p_raw, -1), ll, fv)
        return loss, {"recon": recon, "kl": kl, "mi": mi, "nll": nll, "nll_valid": nvalid}

    @torch.no_grad()
    def predict(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Weights p(z | x) (B, K), means (B, K, T, 2), covs (B, K, T, 2, 2); no gradients."""
        log_w, means, covs = self.forward(t)
        return log_w.exp(), means, covs

    @torch.inference_mode()
    def predict_modes(self, t: dict[str, torch.Tensor], select) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                                           torch.Tensor]:
        """Weights p(z | x) (B, K) of every latent value, and the components of only those that
        ``select(weights) -> (B, M) indices`` picks: indices (B, M), means (B, M, T, 2), covs
        (B, M, T, 2, 2) (float64 numpy, :meth:`decode_numpy`). The closed loop decodes only the
        modes it hands the planner."""
        x = self.encode(t)
        w = torch.softmax(self.p_logits(x), -1)
        idx = torch.as_tensor(select(w), dtype=torch.long, device=x.device)
        means, covs = self.decode_numpy(x, t, idx)
        return w, idx, means, covs


def mixture_nll(log_w: torch.Tensor, ll: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample NLL of the mixture: log-weights (B, K), component log-densities (B, K, T),
    validity (B, T) float -> (-mean over valid steps of max(log sum_k w_k N_k, NLL_FLOOR)
    (B,), mask (B,) of samples with at least one valid step)."""
    lp = torch.logsumexp(log_w.unsqueeze(-1) + ll, 1).clamp(min=NLL_FLOOR)  # (B, T)
    n = valid.sum(-1)
    return -(lp * valid).sum(-1) / n.clamp(min=1), n > 0
