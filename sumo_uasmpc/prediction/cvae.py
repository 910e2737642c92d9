"""Trajectron++-style CVAE over agent-centric samples; HAICU-style with ``use_class_probs``.

Architecture (Salzmann et al. 2020, reduced to what fits a 2-core CPU at 10 ms per step):

* node-history encoder: LSTM over the node's state history (``features.STATE_FIELDS``,
  scaled by ``STATE_SCALE``) plus a validity flag;
* edge encoder: LSTM over each neighbour's history, input = node state, neighbour state minus
  node state, validity flag; the neighbour encodings are combined by additive (Bahdanau)
  attention keyed by the node encoding, empty slots masked out;
* x = [node encoding, attended edge encoding, current node state];
* discrete latent z with K values: p(z | x) from x, q(z | x, y) from x and a bidirectional
  LSTM over the future positions (training only);
* GRU decoder, one pass per latent value (all K in one batch), emitting per-step bivariate
  Gaussians with correlation over the **control**: (heading rate [rad/s], acceleration
  [m/s^2]) through a unicycle for vehicles, velocity [m/s] through a single integrator for
  pedestrians and bicycles (``dynamics.py``). The dynamics of a sample are chosen from its
  *perceived* class at the current step (argmax of the class probabilities; the true class is
  never an input), identically for both variants.
* output: a GMM over positions per step with one component per latent value, weights p(z | x).

HAICU-style (``use_class_probs=True``): the perceived class-probability vector is appended to
the node-history input and to the edge input (the neighbour's vector), at every history step.
Everything else is identical, so any difference in the metrics comes from class uncertainty.

Loss (Trajectron++'s ELBO, exact over the discrete latent instead of sampled):
``-E_q[log p(y | x, z)] + beta KL(q(z | x, y) || p(z | x)) - mi_weight I_q(x; z)``, with the
per-step log-likelihood of the future positions clamped above at ``LOG_P_MAX`` (Trajectron++'s
``log_p_yt_xz_max``) and summed over the valid future steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from sumo_uasmpc.prediction.dynamics import control_covariance, integrate_single_integrator, integrate_unicycle
from sumo_uasmpc.prediction.features import NUM_CLASSES, STATE_DIM, TrajectoryBatch
from sumo_uasmpc.types import CLASSES

__all__ = ["LOG_P_MAX", "NLL_FLOOR", "SINGLE_INTEGRATOR_CLASSES", "STATE_SCALE", "CVAE", "ModelConfig",
           "batch_to_tensors", "gaussian_log_pdf", "mixture_nll"]

#: Input scaling of the state fields (x, y [m], vx, vy [m/s], ax, ay [m/s^2], sin, cos).
STATE_SCALE: tuple[float, ...] = (10.0, 10.0, 5.0, 5.0, 3.0, 3.0, 1.0, 1.0)
#: Upper clamp of the per-step log-likelihood in the training loss (Trajectron++).
LOG_P_MAX: float = 6.0
#: Lower clamp of the per-step mixture log-density in the validation NLL (as metrics.nll).
NLL_FLOOR: float = -20.0
#: Classes integrated with the single integrator; all others use the unicycle.
SINGLE_INTEGRATOR_CLASSES: frozenset[str] = frozenset({"pedestrian", "bicycle"})
#: Output scales: unicycle (omega [rad/s], a [m/s^2]); single integrator velocity [m/s].
UNICYCLE_SCALE: tuple[float, float] = (0.5, 2.0)
VELOCITY_SCALE: float = 2.0


@dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters of :class:`CVAE` (stored in checkpoints; their schema is hashed).

    future_steps: T; future_dt [s]; use_class_probs: HAICU-style inputs; hist_len: L;
    max_neighbours: M; latent_k: K; *_hidden: layer widths; cov_floor [m^2]: added to every
    position covariance (keeps them SPD); log_sigma_min/max: clamp of the control log-stds.
    """

    future_steps: int
    future_dt: float
    use_class_probs: bool = False
    hist_len: int = 11
    hist_dt: float = 0.2
    num_classes: int = NUM_CLASSES
    max_neighbours: int = 8
    latent_k: int = 6
    node_hidden: int = 32
    edge_hidden: int = 32
    future_hidden: int = 16
    dec_hidden: int = 64
    cov_floor: float = 5e-4
    log_sigma_min: float = -6.0
    log_sigma_max: float = 2.0

    def __post_init__(self) -> None:
        if self.future_steps < 1 or not self.future_dt > 0:
            raise ValueError("ModelConfig: future_steps must be >= 1 and future_dt > 0")
        if self.latent_k < 1 or self.cov_floor <= 0:
            raise ValueError("ModelConfig: latent_k must be >= 1 and cov_floor > 0")

    @staticmethod
    def for_data(batch: TrajectoryBatch, use_class_probs: bool, **overrides) -> "ModelConfig":
        """A config matching ``batch``'s shapes and future dt, with optional overrides."""
        return ModelConfig(
            future_steps=batch.future_steps, future_dt=batch.future_dt, use_class_probs=use_class_probs,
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


def gaussian_log_pdf(y: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """Bivariate normal log-density of y (..., 2) under N(mean (..., 2), cov (..., 2, 2)) -> (...)."""
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = a * d - b * b
    dx, dy = y[..., 0] - mean[..., 0], y[..., 1] - mean[..., 1]
    maha = (d * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
    return -0.5 * maha - 0.5 * torch.log(det) - math.log(2.0 * math.pi)


class CVAE(nn.Module):
    """The predictor network (see the module docstring). All tensors in agent frames."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.num_classes if cfg.use_class_probs else 0
        k = cfg.latent_k
        self.register_buffer("state_scale", torch.tensor(STATE_SCALE, dtype=torch.float32), persistent=False)
        si = torch.tensor([CLASSES[i] in SINGLE_INTEGRATOR_CLASSES for i in range(cfg.num_classes)])
        self.register_buffer("si_class", si, persistent=False)
        self.node_lstm = nn.LSTM(STATE_DIM + 1 + c, cfg.node_hidden, batch_first=True)
        self.edge_lstm = nn.LSTM(2 * STATE_DIM + 1 + c, cfg.edge_hidden, batch_first=True)
        self.att_q = nn.Linear(cfg.node_hidden, cfg.edge_hidden, bias=False)
        self.att_k = nn.Linear(cfg.edge_hidden, cfg.edge_hidden)
        self.att_v = nn.Linear(cfg.edge_hidden, 1, bias=False)
        x_dim = cfg.node_hidden + cfg.edge_hidden + STATE_DIM
        self.p_z = nn.Sequential(nn.Linear(x_dim, 32), nn.ReLU(), nn.Linear(32, k))
        self.future_lstm = nn.LSTM(3, cfg.future_hidden, batch_first=True, bidirectional=True)
        self.q_z = nn.Sequential(nn.Linear(x_dim + 2 * cfg.future_hidden, 32), nn.ReLU(), nn.Linear(32, k))
        self.dec_init = nn.Linear(x_dim + k, cfg.dec_hidden)
        self.dec_x = nn.Linear(x_dim, 32)
        self.dec_cell = nn.GRUCell(32 + k + 2, cfg.dec_hidden)
        self.dec_out = nn.Linear(cfg.dec_hidden, 5)
        nn.init.zeros_(self.dec_out.weight)  # untrained: constant velocity with unit-scale noise
        nn.init.zeros_(self.dec_out.bias)

    # ------------------------------------------------------------------ encoder

    def encode(self, t: dict[str, torch.Tensor]) -> torch.Tensor:
        """x (B, x_dim) from the history fields of a tensor dict (see :func:`batch_to_tensors`)."""
        node = t["node_hist"] / self.state_scale  # (B, L, D)
        nval = t["node_valid"].unsqueeze(-1).float()
        parts = [node, nval] + ([t["node_probs"]] if self.cfg.use_class_probs else [])
        _, (h, _) = self.node_lstm(torch.cat(parts, -1))
        h_node = h[-1]  # (B, Hn)

        nbr = t["nbr_hist"] / self.state_scale  # (B, M, L, D)
        b, m, l, _ = nbr.shape
        eval_ = t["nbr_valid"].unsqueeze(-1).float()
        node_b = node.unsqueeze(1).expand(b, m, l, node.shape[-1])
        parts = [node_b, (nbr - node_b) * eval_, eval_]
        if self.cfg.use_class_probs:
            parts.append(t["nbr_probs"])
        if m > 0:
            _, (he, _) = self.edge_lstm(torch.cat(parts, -1).reshape(b * m, l, -1))
            h_edge = he[-1].reshape(b, m, -1)  # (B, M, He)
            present = t["nbr_valid"][..., -1]  # (B, M)
            score = self.att_v(torch.tanh(self.att_q(h_node).unsqueeze(1) + self.att_k(h_edge))).squeeze(-1)
            score = score.masked_fill(~present, float("-inf"))
            w = torch.softmax(score, -1).nan_to_num(0.0)  # a node without neighbours -> zeros
            ctx = (w.unsqueeze(-1) * h_edge).sum(1)
        else:
            ctx = h_node.new_zeros(b, self.cfg.edge_hidden)
        return torch.cat([h_node, ctx, node[:, -1]], -1)

    def q_logits(self, x: torch.Tensor, t: dict[str, torch.Tensor]) -> torch.Tensor:
        """Logits (B, K) of q(z | x, y) from the future positions."""
        fv = t["future_valid"].unsqueeze(-1).float()
        y = torch.cat([t["future"] / self.state_scale[0] * fv, fv], -1)  # (B, T, 3)
        _, (h, _) = self.future_lstm(y)
        return self.q_z(torch.cat([x, h[0], h[1]], -1))

    # ------------------------------------------------------------------ decoder

    def decode(self, x: torch.Tensor, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Position GMM components for every latent value: means (B, K, T, 2) [m] and covs
        (B, K, T, 2, 2) [m^2] in the agent frame."""
        cfg = self.cfg
        b, k, steps, dt = x.shape[0], cfg.latent_k, cfg.future_steps, cfg.future_dt
        eye = torch.eye(k, dtype=x.dtype, device=x.device)
        xk = x.unsqueeze(1).expand(b, k, x.shape[-1]).reshape(b * k, -1)
        zk = eye.unsqueeze(0).expand(b, k, k).reshape(b * k, k)
        h = torch.tanh(self.dec_init(torch.cat([xk, zk], -1)))
        xin = torch.cat([self.dec_x(xk), zk], -1)
        last = t["node_hist"][:, -1]  # (B, D) unscaled
        v0xy = last[:, 2:4].repeat_interleave(k, 0)
        phi0 = torch.atan2(last[:, 6], last[:, 7]).repeat_interleave(k, 0)
        v0 = torch.linalg.vector_norm(last[:, 2:4], dim=-1).repeat_interleave(k, 0)
        si = self.si_class[t["node_probs"][:, -1].argmax(-1)].repeat_interleave(k, 0)  # (B K,)

        prev = torch.zeros(b * k, 2, dtype=x.dtype, device=x.device)
        outs = []
        for _ in range(steps):
            h = self.dec_cell(torch.cat([xin, prev], -1), h)
            o = self.dec_out(h)
            outs.append(o)
            prev = o[:, :2]
        o = torch.stack(outs, 1)  # (B K, T, 5)
        log_sigma = o[..., 2:4].clamp(cfg.log_sigma_min, cfg.log_sigma_max)
        rho = 0.95 * torch.tanh(o[..., 4])
        uni_scale = o.new_tensor(UNICYCLE_SCALE)
        mu_uni = o[..., :2] * uni_scale
        cov_uni = control_covariance(log_sigma + torch.log(uni_scale), rho)
        mu_si = v0xy.unsqueeze(1) + VELOCITY_SCALE * o[..., :2]  # residual on the current velocity
        cov_si = control_covariance(log_sigma + math.log(VELOCITY_SCALE), rho)
        m_u, c_u = integrate_unicycle(mu_uni, cov_uni, phi0, v0, dt, cfg.cov_floor)
        m_s, c_s = integrate_single_integrator(mu_si, cov_si, dt, cfg.cov_floor)
        means = torch.where(si[:, None, None], m_s, m_u)
        covs = torch.where(si[:, None, None, None], c_s, c_u)
        return means.reshape(b, k, steps, 2), covs.reshape(b, k, steps, 2, 2)

    # ------------------------------------------------------------------ API

    def forward(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The predictive GMM: log-weights log p(z | x) (B, K), means (B, K, T, 2) [m],
        covs (B, K, T, 2, 2) [m^2], agent frames."""
        x = self.encode(t)
        means, covs = self.decode(x, t)
        return torch.log_softmax(self.p_z(x), -1), means, covs

    def losses(
        self, t: dict[str, torch.Tensor], kl_weight: float, mi_weight: float = 0.0
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss (scalar, mean over the batch) and per-sample terms.

        Returns ``(loss, {'recon': (B,), 'kl': (B,), 'mi': (), 'nll': (B,), 'nll_valid': (B,)})``
        where ``nll`` is the validation metric: -mean over valid steps of the p(z | x) mixture
        log-density, clamped below at ``NLL_FLOOR`` (as ``metrics.prediction.nll``).
        """
        x = self.encode(t)
        means, covs = self.decode(x, t)
        log_p = torch.log_softmax(self.p_z(x), -1)
        log_q = torch.log_softmax(self.q_logits(x, t), -1)
        fv = t["future_valid"].float()  # (B, T)
        ll = gaussian_log_pdf(t["future"].unsqueeze(1), means, covs)  # (B, K, T)
        ll_clamped = ll.clamp(max=LOG_P_MAX) * fv.unsqueeze(1)
        q = log_q.exp()
        recon = (q * ll_clamped.sum(-1)).sum(-1)  # E_q[log p(y | x, z)]
        kl = (q * (log_q - log_p)).sum(-1)
        q_mean = q.mean(0)
        mi = -(q_mean * torch.log(q_mean + 1e-12)).sum() + (q * log_q).sum(-1).mean()
        loss = (-recon + kl_weight * kl).mean() - mi_weight * mi
        nll, nvalid = mixture_nll(log_p, ll, fv)
        return loss, {"recon": recon, "kl": kl, "mi": mi, "nll": nll, "nll_valid": nvalid}

    @torch.no_grad()
    def predict(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Weights p(z | x) (B, K), means (B, K, T, 2), covs (B, K, T, 2, 2); no gradients."""
        log_w, means, covs = self.forward(t)
        return log_w.exp(), means, covs


def mixture_nll(log_w: torch.Tensor, ll: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample NLL of the mixture: log-weights (B, K), component log-densities (B, K, T),
    validity (B, T) float -> (-mean over valid steps of max(log sum_k w_k N_k, NLL_FLOOR)
    (B,), mask (B,) of samples with at least one valid step)."""
    lp = torch.logsumexp(log_w.unsqueeze(-1) + ll, 1).clamp(min=NLL_FLOOR)  # (B, T)
    n = valid.sum(-1)
    return -(lp * valid).sum(-1) / n.clamp(min=1), n > 0
