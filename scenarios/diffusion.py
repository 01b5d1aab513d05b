"""The guided diffusion generator of hidden agents (paper, Occlusion Interaction Data Generation). Torch.

Imported lazily (``scenarios.generators.make_generator("diffusion")``); nothing else in ``scenarios``
imports torch. Pieces, each kept apart:

* ``DDPMSchedule`` (numpy, no network): betas, the forward marginal q(u_k | u_0) and the posterior
  q(u_{k-1} | u_k, u_0) whose mean is the paper's
  ``mu_k = sqrt(alpha_k)(1 - abar_{k-1})/(1 - abar_k) u_k + sqrt(abar_{k-1}) beta_k/(1 - abar_k) a_hat``.
* ``bicycle_rollout``: controls u_t = (acceleration, yaw rate) for 8 s at 10 Hz -> states (x, y, yaw, v)
  by the kinematic model (midpoint heading, so a constant yaw rate draws an exact circle of radius v/omega).
* ``SceneEncoder`` + ``Denoiser`` (``ControlDiffusion``): a transformer over the target agent's history
  (1.1 s, 11 steps; only its current state for a sampled hidden agent), the histories of the nearest
  agents and the nearest lane polylines, all in the target agent's frame at the current step; the
  denoiser D_theta(u_k, k, context) predicts the clean controls a_hat (MSE training, paper).
* Guidance (paper's F(u) and update): at every reverse step, a gradient step of size ``lambda *
  sigma_k`` that lowers ``lambda_1 * closest approach to the ego (+ lambda_other * to other agents) +
  lambda_2 * road violation`` (the signed distance of ``scenarios.drivable``). The paper's signs are
  loose; here guidance *lowers* the closest approach and *keeps* agents on the road. As the paper
  writes it (``GuidanceConfig.through_denoiser``, default), the step moves the noisy controls u_k along
  the gradient of F(D_theta(u_k)) taken back through the bicycle model and the denoiser; the earlier
  shortcut (an option) steps the clean-control estimate a_hat instead, through the bicycle model only;
  sigma_k = sqrt(1 - abar_k).

Frames and units: controls are frame-free ([m/s^2], [rad/s]); the network sees positions divided by
``position_scale_m`` and controls divided by ``accel_scale_mps2`` / ``yaw_rate_scale_radps``.
Dimension letters: B batch, S samples, T time steps (80 controls), N agents, L lanes, P points.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from scenarios.drivable import DrivableArea, build_drivable_area
from scenarios.generators import Generator, register_generator
from scenarios.geometry import wrap_angle_rad
from scenarios.hidden import HiddenAgent, InitialState, first_visible_steps, fresh_agent_ids
from scenarios.model import ObjectType, Scenario
from scenarios.provenance import code_version, read_checkpoint, tracks_digest, write_checkpoint
from scenarios.render import save_figure
from scenarios.visibility import FovConfig

CHECKPOINT_DIR = Path(__file__).parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "diffusion_default.pt"
CHECKPOINT_FORMAT = 1


# --------------------------------------------------------------------------------------------
# Configs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DiffusionConfig:
    """The model and its data layout (stored in every checkpoint; a mismatch refuses to load).

    Attributes:
        d_model: token width.
        heads: attention heads.
        encoder_layers: scene-encoder transformer layers.
        decoder_layers: denoiser transformer layers (cross-attending to the scene tokens).
        history_steps: observed states per agent (11 = 1.1 s at 10 Hz, the paper's history).
        horizon_steps: controls per future (80 = 8 s at 10 Hz).
        chunk_steps: controls per denoiser token (80 / 8 = 10 tokens).
        max_agents: nearest other agents encoded.
        max_lanes: nearest lane pieces encoded.
        lane_points: points per lane piece.
        lane_piece_m: [m] lane polylines are cut into pieces this long.
        context_radius_m: [m] agents and lane pieces farther than this are left out.
        diffusion_steps: K, reverse steps.
        schedule: ``cosine`` (improved DDPM) or ``linear`` betas.
        dt_s: [s] control step.
        position_scale_m, accel_scale_mps2, yaw_rate_scale_radps, speed_scale_mps: normalisation.
    """

    d_model: int = 64
    heads: int = 4
    encoder_layers: int = 2
    decoder_layers: int = 2
    history_steps: int = 11
    horizon_steps: int = 80
    chunk_steps: int = 8
    max_agents: int = 16
    max_lanes: int = 24
    lane_points: int = 10
    lane_piece_m: float = 20.0
    context_radius_m: float = 60.0
    diffusion_steps: int = 32
    schedule: str = "cosine"
    dt_s: float = 0.1
    position_scale_m: float = 20.0
    accel_scale_mps2: float = 2.0
    yaw_rate_scale_radps: float = 0.3
    speed_scale_mps: float = 10.0

    def __post_init__(self) -> None:
        if self.horizon_steps % self.chunk_steps:
            raise ValueError(f"DiffusionConfig: horizon_steps {self.horizon_steps} must be a multiple of "
                             f"chunk_steps {self.chunk_steps}")
        if self.d_model % self.heads:
            raise ValueError(f"DiffusionConfig: d_model {self.d_model} must be a multiple of heads {self.heads}")
        if self.schedule not in ("cosine", "linear"):
            raise ValueError(f"DiffusionConfig.schedule: expected cosine or linear, got {self.schedule!r}")
        for name in ("history_steps", "max_agents", "max_lanes", "lane_points", "diffusion_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"DiffusionConfig.{name} must be >= 1")


@dataclass(frozen=True)
class GuidanceConfig:
    """Guidance weights (paper: lambda_1, lambda_2, lambda; values not given). Recorded with every sample.

    Attributes:
        step_size: lambda, scale of the gradient step (times sigma_k); 0 turns guidance off.
        adversarial_weight: lambda_1, on the smooth closest approach to the ego [m].
        other_agents_weight: on the smooth closest approach to the other logged agents [m] (0: ego only).
        road_weight: lambda_2, on the mean squared road violation (signed distance + margin, > 0) [m^2].
        road_margin_m: [m] the road term starts this far inside the drivable area's edge.
        softmin_temperature_m: [m] temperature of the smooth minimum over time.
        max_grad_norm: per-sample gradient norm cap (normalised control units).
        through_denoiser: the paper's update, u_k <- u_k - lambda sigma_k grad_{u_k} F(D_theta(u_k)): the
            gradient of F taken back through the bicycle model *and the denoiser* to the noisy controls
            u_k, then a_hat = D_theta(u_k) of the moved u_k (True, the default). False: the earlier
            shortcut, a step on the clean estimate a_hat itself (the gradient through the bicycle model
            only, no backward pass through the network and no second denoiser call).
    """

    step_size: float = 1.0
    adversarial_weight: float = 1.0
    other_agents_weight: float = 0.0
    road_weight: float = 10.0
    road_margin_m: float = 0.5
    softmin_temperature_m: float = 1.0
    max_grad_norm: float = 4.0
    through_denoiser: bool = True

    @property
    def enabled(self) -> bool:
        return self.step_size > 0 and (self.adversarial_weight > 0 or self.road_weight > 0
                                       or self.other_agents_weight > 0)


# --------------------------------------------------------------------------------------------
# DDPM schedule (numpy, independent of the network)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DDPMSchedule:
    """Betas and derived quantities, index k = 1..K (index 0 holds abar_0 = 1).

    Attributes:
        betas: (K + 1,) float64, beta_k (beta_0 = 0 unused).
        alphas: (K + 1,) 1 - beta_k.
        alpha_bars: (K + 1,) prod_{j <= k} alpha_j (abar_0 = 1).
    """

    betas: np.ndarray
    alphas: np.ndarray
    alpha_bars: np.ndarray

    @staticmethod
    def make(num_steps: int, kind: str = "cosine", beta_start: float = 1e-4, beta_end: float = 0.02) -> DDPMSchedule:
        """Linear betas (Ho et al. 2020) or the cosine schedule (Nichol & Dhariwal 2021, s = 0.008)."""
        if num_steps < 1:
            raise ValueError(f"DDPMSchedule: num_steps must be >= 1, got {num_steps}")
        if kind == "linear":
            betas = np.linspace(beta_start, beta_end, num_steps)
        elif kind == "cosine":
            s = 0.008
            k = np.arange(num_steps + 1) / num_steps
            f = np.cos((k + s) / (1 + s) * math.pi / 2) ** 2
            betas = np.clip(1.0 - f[1:] / f[:-1], 1e-5, 0.999)
        else:
            raise ValueError(f"DDPMSchedule: unknown kind {kind!r} (cosine, linear)")
        betas = np.concatenate([[0.0], betas])
        alphas = 1.0 - betas
        return DDPMSchedule(betas=betas, alphas=alphas, alpha_bars=np.cumprod(alphas))

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0] - 1)

    def q_sample(self, u0: np.ndarray, k: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Forward marginal q(u_k | u_0) = N(sqrt(abar_k) u_0, (1 - abar_k) I), eq. (4) of Ho et al."""
        abar = self.alpha_bars[np.asarray(k)].reshape(-1, *([1] * (np.ndim(u0) - 1)))
        return np.sqrt(abar) * u0 + np.sqrt(1.0 - abar) * noise

    def posterior_coefficients(self, k: int) -> tuple[float, float]:
        """(c_u, c_a) of the paper's posterior mean mu_k = c_u u_k + c_a a_hat, eq. (7) of Ho et al."""
        abar, abar_prev = self.alpha_bars[k], self.alpha_bars[k - 1]
        c_u = math.sqrt(self.alphas[k]) * (1.0 - abar_prev) / (1.0 - abar)
        c_a = math.sqrt(abar_prev) * self.betas[k] / (1.0 - abar)
        return c_u, c_a

    def posterior_mean(self, u_k: np.ndarray, a_hat: np.ndarray, k: int) -> np.ndarray:
        c_u, c_a = self.posterior_coefficients(k)
        return c_u * u_k + c_a * a_hat

    def posterior_variance(self, k: int) -> float:
        """beta_tilde_k = (1 - abar_{k-1}) / (1 - abar_k) beta_k."""
        return float((1.0 - self.alpha_bars[k - 1]) / (1.0 - self.alpha_bars[k]) * self.betas[k])

    def noise_level(self, k: int) -> float:
        """sigma_k of the guidance step: sqrt(1 - abar_k), the std of u_k around sqrt(abar_k) u_0."""
        return float(math.sqrt(1.0 - self.alpha_bars[k]))


# --------------------------------------------------------------------------------------------
# Kinematic model
# --------------------------------------------------------------------------------------------


def bicycle_rollout(initial: torch.Tensor, controls: torch.Tensor, dt_s: float) -> torch.Tensor:
    """States from controls (differentiable, vectorised over time).

    Kinematic model with yaw-rate input, integrated exactly for piecewise-constant controls:

    1. yaw_t = yaw_0 + dt sum_{j < t} omega_j.
    2. v_t = max(v_0 + dt sum_{j < t} a_j, 0) (a vehicle does not reverse).
    3. Over step t the vehicle moves along an arc at the step's mean speed: its chord is
       dt (v_t + v_{t+1})/2 sinc(omega_t dt / 2) long, along the midpoint heading yaw_t + omega_t dt / 2.
       At constant speed and yaw rate every point lies on the circle of radius v / omega.

    Args:
        initial: (B, 4) [x_m, y_m, yaw_rad, v_mps].
        controls: (B, T, 2) [accel_mps2, yaw_rate_radps].

    Returns:
        (B, T + 1, 4) states, the initial one first.
    """
    accel, omega = controls[..., 0], controls[..., 1]  # (B, T)
    zero = torch.zeros_like(accel[:, :1])
    yaw = initial[:, 2:3] + torch.cat([zero, torch.cumsum(omega * dt_s, dim=1)], dim=1)  # (B, T + 1)
    v = torch.clamp(initial[:, 3:4] + torch.cat([zero, torch.cumsum(accel * dt_s, dim=1)], dim=1), min=0.0)
    heading = yaw[:, :-1] + 0.5 * omega * dt_s  # (B, T)
    chord = 0.5 * (v[:, :-1] + v[:, 1:]) * dt_s * torch.special.sinc(omega * dt_s / (2 * math.pi))  # (B, T)
    x = initial[:, 0:1] + torch.cat([zero, torch.cumsum(chord * torch.cos(heading), dim=1)], dim=1)
    y = initial[:, 1:2] + torch.cat([zero, torch.cumsum(chord * torch.sin(heading), dim=1)], dim=1)
    return torch.stack([x, y, yaw, v], dim=-1)  # (B, T + 1, 4)


# --------------------------------------------------------------------------------------------
# Scene context (numpy features in the target agent's frame)
# --------------------------------------------------------------------------------------------

AGENT_FEATURES = 6  # x, y, cos, sin, speed, valid
LANE_FEATURES = 4  # x, y, cos, sin


@dataclass(frozen=True, eq=False)
class Context:
    """Network input of B targets.

    Attributes:
        target: (B, H, 6) the target's history (x, y, cos, sin, v, valid) in its own frame.
        agents: (B, N, H, 6) the nearest other agents' histories.
        agent_mask: (B, N) bool, a real agent.
        lanes: (B, L, P, 4) nearest lane pieces (x, y, cos, sin).
        lane_mask: (B, L) bool.
    """

    target: np.ndarray
    agents: np.ndarray
    agent_mask: np.ndarray
    lanes: np.ndarray
    lane_mask: np.ndarray

    @staticmethod
    def stack(items: Sequence[Context]) -> Context:
        return Context(*(np.concatenate([getattr(c, f.name) for c in items]) for f in dataclasses.fields(Context)))

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: torch.as_tensor(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _lane_pieces(scenario: Scenario, config: DiffusionConfig) -> np.ndarray:
    """(Q, P, 2) lane pieces of ``lane_piece_m``, resampled to ``lane_points`` points each (cached per map)."""
    cached = _PIECES.get(id(scenario.road_map))
    if cached is not None and cached[0] is scenario.road_map:
        return cached[1]
    pieces = []
    for lane in scenario.road_map.lanes:
        xy = lane.xy_m
        if xy.shape[0] < 2:
            continue
        # np.hypot, not scenarios.geometry.arc_length_m's norm: the two differ in the last bit on about one lane
        # in five, and the shipped generator was trained on these pieces.
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        n = max(math.ceil(s[-1] / config.lane_piece_m), 1)
        for i in range(n):
            at = np.linspace(s[-1] * i / n, s[-1] * (i + 1) / n, config.lane_points)
            pieces.append(np.column_stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])]))
    array = np.stack(pieces) if pieces else np.zeros((0, config.lane_points, 2))
    _PIECES.clear()
    _PIECES[id(scenario.road_map)] = (scenario.road_map, array)
    return array


_PIECES: dict[int, tuple[Any, np.ndarray]] = {}


def _to_frame(xy: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    rel = xy - origin
    return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], axis=-1)


def build_context(scenario: Scenario, step: int, origin_xy_m: np.ndarray, yaw_rad: float, speed_mps: float,
                  config: DiffusionConfig, target_track: int | None = None) -> Context:
    """The context of one target at ``step``: its logged history where ``target_track`` is given, else
    (a sampled hidden agent) only its current state; the other valid agents and the lanes around it."""
    tracks = scenario.tracks
    h = config.history_steps
    steps = np.arange(step - h + 1, step + 1)  # (H,)
    inside = steps >= 0
    take = np.clip(steps, 0, tracks.num_steps - 1)
    scale = config.position_scale_m

    def history(a: int) -> np.ndarray:
        valid = tracks.valid[a, take] & inside  # (H,)
        xy = _to_frame(tracks.xy_m[a, take], origin_xy_m, yaw_rad) / scale
        yaw = tracks.yaw_rad[a, take] - yaw_rad
        speed = tracks.speed_mps[a, take] / config.speed_scale_mps
        out = np.column_stack([xy, np.cos(yaw), np.sin(yaw), speed, valid.astype(np.float64)])
        return np.where(valid[:, None], out, 0.0)

    if target_track is None:
        target = np.zeros((h, AGENT_FEATURES))
        target[-1] = [0.0, 0.0, 1.0, 0.0, speed_mps / config.speed_scale_mps, 1.0]
    else:
        target = history(target_track)
    others = [a for a in range(tracks.num_agents) if a != target_track and tracks.valid[a, step]]
    distance = np.array([np.hypot(*(tracks.xy_m[a, step] - origin_xy_m)) for a in others])
    order = [others[i] for i in np.argsort(distance, kind="stable") if distance[i] <= config.context_radius_m]
    order = order[:config.max_agents]
    agents = np.zeros((config.max_agents, h, AGENT_FEATURES))
    agent_mask = np.zeros(config.max_agents, bool)
    for j, a in enumerate(order):
        agents[j], agent_mask[j] = history(a), True
    pieces = _lane_pieces(scenario, config)  # (Q, P, 2)
    lanes = np.zeros((config.max_lanes, config.lane_points, LANE_FEATURES))
    lane_mask = np.zeros(config.max_lanes, bool)
    if pieces.shape[0]:
        gap = np.hypot(*(pieces - origin_xy_m).transpose(2, 0, 1)).min(axis=1)  # (Q,)
        near = np.argsort(gap, kind="stable")[:config.max_lanes]
        near = near[gap[near] <= config.context_radius_m]
        local = _to_frame(pieces[near], origin_xy_m, yaw_rad)  # (L, P, 2)
        direction = np.diff(local, axis=1, append=local[:, -1:] + (local[:, -1:] - local[:, -2:-1]))
        heading = np.arctan2(direction[..., 1], direction[..., 0])
        lanes[:near.size] = np.concatenate([local / scale, np.cos(heading)[..., None], np.sin(heading)[..., None]],
                                           axis=-1)
        lane_mask[:near.size] = True
    return Context(target[None], agents[None], agent_mask[None], lanes[None], lane_mask[None])


def logged_controls(scenario: Scenario, track: int, step: int, config: DiffusionConfig) -> np.ndarray | None:
    """(T, 2) [accel_mps2, yaw_rate_radps] of a logged track from ``step`` on, or None where not valid throughout."""
    tracks = scenario.tracks
    end = step + config.horizon_steps
    if end >= tracks.num_steps or not tracks.valid[track, step:end + 1].all():
        return None
    speed = tracks.speed_mps[track, step:end + 1]
    yaw = tracks.yaw_rad[track, step:end + 1]
    accel = np.diff(speed) / config.dt_s
    yaw_rate = wrap_angle_rad(np.diff(yaw)) / config.dt_s
    return np.column_stack([accel, yaw_rate])


# --------------------------------------------------------------------------------------------
# Network
# --------------------------------------------------------------------------------------------


def _step_embedding(k: torch.Tensor, dim: int) -> torch.Tensor:
    """(B, dim) sinusoidal embedding of the diffusion step (B,)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)  # (half,)
    angle = k.float()[:, None] * freq[None, :]  # (B, half)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


class ControlDiffusion(nn.Module):
    """Scene encoder (transformer over agent and lane tokens) and the denoiser D_theta(u_k, k, context)."""

    def __init__(self, config: DiffusionConfig) -> None:
        super().__init__()
        self.config = config
        d, h = config.d_model, config.history_steps
        self.target_in = nn.Sequential(nn.Linear(h * AGENT_FEATURES, d), nn.GELU(), nn.Linear(d, d))
        self.agent_in = nn.Sequential(nn.Linear(h * AGENT_FEATURES, d), nn.GELU(), nn.Linear(d, d))
        self.lane_in = nn.Sequential(nn.Linear(config.lane_points * LANE_FEATURES, d), nn.GELU(), nn.Linear(d, d))
        self.kind = nn.Embedding(3, d)  # target, agent, lane
        self.encoder = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(d, config.heads, 2 * d, dropout=0.0, batch_first=True), config.encoder_layers,
            enable_nested_tensor=False)
        chunks = config.horizon_steps // config.chunk_steps
        self.control_in = nn.Linear(2 * config.chunk_steps, d)
        self.position = nn.Parameter(torch.zeros(1, chunks, d))
        self.step_mlp = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(d, config.heads, 2 * d, dropout=0.0, batch_first=True), config.decoder_layers)
        self.control_out = nn.Linear(d, 2 * config.chunk_steps)

    def encode(self, ctx: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Scene tokens (B, 1 + N + L, d) and their padding mask (B, 1 + N + L) (True = padding)."""
        b = ctx["target"].shape[0]
        target = self.target_in(ctx["target"].float().reshape(b, 1, -1)) + self.kind.weight[0]  # (B, 1, d)
        n = ctx["agents"].shape[1]
        agents = self.agent_in(ctx["agents"].float().reshape(b, n, -1)) + self.kind.weight[1]  # (B, N, d)
        m = ctx["lanes"].shape[1]
        lanes = self.lane_in(ctx["lanes"].float().reshape(b, m, -1)) + self.kind.weight[2]  # (B, L, d)
        tokens = torch.cat([target, agents, lanes], dim=1)  # (B, 1 + N + L, d)
        padding = torch.cat([torch.zeros(b, 1, dtype=torch.bool), ~ctx["agent_mask"], ~ctx["lane_mask"]], dim=1)
        return self.encoder(tokens, src_key_padding_mask=padding), padding

    def denoise(self, u_k: torch.Tensor, k: torch.Tensor, memory: torch.Tensor, padding: torch.Tensor) -> torch.Tensor:
        """a_hat (B, T, 2): the clean normalised controls predicted from noisy ones u_k (B, T, 2) at steps k (B,)."""
        b = u_k.shape[0]
        chunks = u_k.reshape(b, -1, 2 * self.config.chunk_steps)  # (B, C, 2 * chunk)
        step = self.step_mlp(_step_embedding(k, self.config.d_model))[:, None, :]  # (B, 1, d)
        tokens = self.control_in(chunks) + self.position + step  # (B, C, d)
        out = self.decoder(tokens, memory, memory_key_padding_mask=padding)  # (B, C, d)
        return self.control_out(out).reshape(b, self.config.horizon_steps, 2)


def normalise_controls(controls: np.ndarray | torch.Tensor, config: DiffusionConfig) -> Any:
    scale = np.array([config.accel_scale_mps2, config.yaw_rate_scale_radps])
    return controls / (torch.as_tensor(scale, dtype=controls.dtype) if isinstance(controls, torch.Tensor) else scale)


def denormalise_controls(controls: torch.Tensor, config: DiffusionConfig) -> torch.Tensor:
    scale = torch.tensor([config.accel_scale_mps2, config.yaw_rate_scale_radps], dtype=controls.dtype)
    return controls * scale


def diffusion_loss(model: ControlDiffusion, schedule: DDPMSchedule, ctx: dict[str, torch.Tensor], u0: torch.Tensor,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """MSE between D_theta(u_k, k) and the clean controls u_0, k uniform on 1..K (paper: MSE)."""
    b = u0.shape[0]
    k = torch.randint(1, schedule.num_steps + 1, (b,), generator=generator)
    noise = torch.randn(u0.shape, generator=generator)
    abar = torch.as_tensor(schedule.alpha_bars, dtype=torch.float32)[k][:, None, None]
    u_k = abar.sqrt() * u0 + (1 - abar).sqrt() * noise  # forward marginal q(u_k | u_0)
    memory, padding = model.encode(ctx)
    return torch.mean((model.denoise(u_k, k, memory, padding) - u0) ** 2)


# --------------------------------------------------------------------------------------------
# Guidance objective
# --------------------------------------------------------------------------------------------


def _bilinear(area: DrivableArea, values: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Signed distance (...) at xy (..., 2): the bilinear formula of ``DrivableArea.signed_distance_m``."""
    h, w = values.shape
    u = (xy[..., 0] - float(area.origin_m[0])) / area.resolution_m
    v = (xy[..., 1] - float(area.origin_m[1])) / area.resolution_m
    uc, vc = u.clamp(0.0, w - 1.0), v.clamp(0.0, h - 1.0)
    outside = torch.sqrt((u - uc) ** 2 + (v - vc) ** 2 + 1e-12) * area.resolution_m
    u0 = torch.clamp(torch.floor(uc), max=max(w - 2, 0)).long()
    v0 = torch.clamp(torch.floor(vc), max=max(h - 2, 0)).long()
    u1, v1 = torch.clamp(u0 + 1, max=w - 1), torch.clamp(v0 + 1, max=h - 1)
    fu, fv = uc - u0, vc - v0
    value = ((1 - fu) * (1 - fv) * values[v0, u0] + fu * (1 - fv) * values[v0, u1]
             + (1 - fu) * fv * values[v1, u0] + fu * fv * values[v1, u1])
    return value + outside


@dataclass(frozen=True, eq=False)
class GuidanceTargets:
    """What guidance pulls toward and keeps away from, in the world frame, over the T + 1 states.

    Attributes:
        ego_xy_m: (T + 1, 2) the ego's logged positions from the start step.
        ego_valid: (T + 1,) bool.
        others_xy_m: (M, T + 1, 2) other logged agents' positions (for ``other_agents_weight``).
        others_valid: (M, T + 1) bool.
        drivable: the drivable area.
    """

    ego_xy_m: np.ndarray
    ego_valid: np.ndarray
    others_xy_m: np.ndarray
    others_valid: np.ndarray
    drivable: DrivableArea


def _softmin(distance: torch.Tensor, valid: torch.Tensor, temperature: float) -> torch.Tensor:
    """Smooth minimum over the last axis of the valid entries (-tau logsumexp(-d / tau))."""
    masked = torch.where(valid, -distance / temperature, torch.full_like(distance, -1e9))
    return -temperature * torch.logsumexp(masked, dim=-1)


def guidance_objective(states: torch.Tensor, targets: GuidanceTargets, config: GuidanceConfig,
                       sdf: torch.Tensor) -> torch.Tensor:
    """(B,) F per future: lambda_1 closest approach to the ego (+ others) + lambda_2 road violation."""
    xy = states[..., :2]  # (B, T + 1, 2)
    total = torch.zeros(xy.shape[0], dtype=xy.dtype)
    if config.adversarial_weight > 0 and targets.ego_valid.any():
        ego = torch.as_tensor(targets.ego_xy_m, dtype=xy.dtype)
        d = torch.sqrt(((xy - ego[None]) ** 2).sum(-1) + 1e-9)  # (B, T + 1)
        valid = torch.as_tensor(targets.ego_valid)[None].expand_as(d)
        total = total + config.adversarial_weight * _softmin(d, valid, config.softmin_temperature_m)
    if config.other_agents_weight > 0 and targets.others_xy_m.shape[0]:
        others = torch.as_tensor(targets.others_xy_m, dtype=xy.dtype)  # (M, T + 1, 2)
        d = torch.sqrt(((xy[:, None] - others[None]) ** 2).sum(-1) + 1e-9)  # (B, M, T + 1)
        valid = torch.as_tensor(targets.others_valid)[None].expand_as(d)
        per_other = _softmin(d.reshape(d.shape[0], -1), valid.reshape(d.shape[0], -1), config.softmin_temperature_m)
        total = total + config.other_agents_weight * per_other
    if config.road_weight > 0:
        sd = _bilinear(targets.drivable, sdf, xy)  # (B, T + 1)
        total = total + config.road_weight * torch.relu(sd + config.road_margin_m).pow(2).mean(-1)
    return total


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def sample_controls(model: ControlDiffusion, schedule: DDPMSchedule, ctx: dict[str, torch.Tensor],
                    initial_world: torch.Tensor, num_samples: int, generator: torch.Generator,
                    guidance: GuidanceConfig | None = None, targets: GuidanceTargets | None = None) -> torch.Tensor:
    """Reverse diffusion (ancestral DDPM) with guidance at every step.

    For k = K..1:
      1. Guidance through the denoiser (paper eq. update_rule, ``through_denoiser``):
         u_k <- u_k - lambda sigma_k grad_{u_k} F(rollout(D_theta(u_k, k, context))), the per-future
         gradient norm capped at ``max_grad_norm`` (F is lowered: closer to the ego, on the road).
      2. a_hat = D_theta(u_k, k, context) (clean normalised controls) of the guided u_k.
         (Shortcut, ``through_denoiser = False``: a_hat = D_theta(u_k) first, then
         a_hat <- a_hat - lambda sigma_k grad_{a_hat} F(rollout(a_hat)), no gradient through the network.)
      3. u_{k-1} = mu_k(u_k, a_hat) + sqrt(beta_tilde_k) z (z = 0 at k = 1), mu_k the paper's posterior mean.

    Args:
        ctx: contexts of B targets; initial_world: (B, 4) [x, y, yaw, v] world states.
        num_samples: S futures per target.

    Returns:
        (B, S, T, 2) controls [accel_mps2, yaw_rate_radps].
    """
    config = model.config
    b = initial_world.shape[0]
    guide = guidance is not None and guidance.enabled and targets is not None
    sdf = torch.tensor(targets.drivable.values_m, dtype=torch.float32) if guide else None
    with torch.no_grad():
        memory, padding = model.encode(ctx)
        memory = memory.repeat_interleave(num_samples, dim=0)  # (B S, tokens, d)
        padding = padding.repeat_interleave(num_samples, dim=0)
    initial = initial_world.float().repeat_interleave(num_samples, dim=0)  # (B S, 4)
    u = torch.randn((b * num_samples, config.horizon_steps, 2), generator=generator)
    def capped(grad: torch.Tensor) -> torch.Tensor:
        norm = grad.flatten(1).norm(dim=1).clamp(min=1e-12)[:, None, None]
        return grad * torch.clamp(guidance.max_grad_norm / norm, max=1.0)

    for k in range(schedule.num_steps, 0, -1):
        steps = torch.full((u.shape[0],), k, dtype=torch.long)
        if guide and guidance.through_denoiser:
            u_var = u.detach().requires_grad_(True)
            with torch.enable_grad():
                a_var = model.denoise(u_var, steps, memory, padding)  # (B S, T, 2)
                states = bicycle_rollout(initial, denormalise_controls(a_var, config), config.dt_s)
                objective = guidance_objective(states, targets, guidance, sdf).sum()
                (grad,) = torch.autograd.grad(objective, u_var)
            u = u - guidance.step_size * schedule.noise_level(k) * capped(grad)
        with torch.no_grad():
            a_hat = model.denoise(u, steps, memory, padding)  # (B S, T, 2)
        if guide and not guidance.through_denoiser:
            a_var = a_hat.detach().requires_grad_(True)
            states = bicycle_rollout(initial, denormalise_controls(a_var, config), config.dt_s)
            objective = guidance_objective(states, targets, guidance, sdf).sum()
            (grad,) = torch.autograd.grad(objective, a_var)
            a_hat = a_hat - guidance.step_size * schedule.noise_level(k) * capped(grad)
        c_u, c_a = schedule.posterior_coefficients(k)
        mean = c_u * u + c_a * a_hat
        if k > 1:
            u = mean + math.sqrt(schedule.posterior_variance(k)) * torch.randn(u.shape, generator=generator)
        else:
            u = mean
    controls = denormalise_controls(u.detach(), config)
    return controls.reshape(b, num_samples, config.horizon_steps, 2)


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------


def save_checkpoint(path: str | Path, model: ControlDiffusion, provenance: dict[str, Any]) -> Path:
    return write_checkpoint(path, {"format": CHECKPOINT_FORMAT, "config": dataclasses.asdict(model.config),
                                   "provenance": provenance, "state_dict": model.state_dict()})


def load_checkpoint(path: str | Path | None = None) -> tuple[ControlDiffusion, dict[str, Any]]:
    """The model of a checkpoint and its provenance; a config or weights that do not fit this code raise."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise ValueError(f"diffusion checkpoint {path} not found (train one: riskmap train generator)")
    data = read_checkpoint(path, CHECKPOINT_FORMAT, "diffusion")
    stored = data["config"]
    known = {f.name for f in dataclasses.fields(DiffusionConfig)}
    if set(stored) != known:
        raise ValueError(f"{path}: its DiffusionConfig does not match this code: unknown fields "
                         f"{sorted(set(stored) - known)}, missing fields {sorted(known - set(stored))}; retrain it")
    model = ControlDiffusion(DiffusionConfig(**stored))
    try:
        model.load_state_dict(data["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{path}: its weights do not fit the model of its config: {error}") from None
    model.eval()
    return model, dict(data.get("provenance", {}))


# --------------------------------------------------------------------------------------------
# The generator
# --------------------------------------------------------------------------------------------


def _guidance_targets(scenario: Scenario, ego_index: int, step: int, horizon: int, drivable: DrivableArea,
                      exclude: Sequence[int] = ()) -> GuidanceTargets:
    tracks = scenario.tracks
    steps = np.arange(step, step + horizon + 1)
    inside = steps < tracks.num_steps
    take = np.minimum(steps, tracks.num_steps - 1)
    ego_valid = tracks.valid[ego_index, take] & inside
    others = [a for a in range(tracks.num_agents) if a != ego_index and a not in exclude and tracks.valid[a, step]]
    return GuidanceTargets(ego_xy_m=tracks.xy_m[ego_index, take], ego_valid=ego_valid,
                           others_xy_m=tracks.xy_m[others][:, take] if others else np.zeros((0, steps.size, 2)),
                           others_valid=(tracks.valid[others][:, take] & inside) if others
                           else np.zeros((0, steps.size), bool), drivable=drivable)


@register_generator("diffusion")
class DiffusionGenerator(Generator):
    """Guided diffusion futures from sampled initial states (and for logged agents, ``logged_futures``).

    Args:
        checkpoint: a checkpoint path (default: the shipped ``diffusion_default.pt``).
        guidance: guidance weights (recorded in ``last_record``).
        model: an already loaded model (tests), instead of a checkpoint.
        threads: torch threads while sampling (1: no oversubscription beside worker processes; None: torch's).
    """

    name = "diffusion"

    def __init__(self, checkpoint: str | Path | None = None, guidance: GuidanceConfig | None = None,
                 horizon_s: float = 8.0, fov: FovConfig | None = None, model: ControlDiffusion | None = None,
                 threads: int | None = 1) -> None:
        super().__init__(horizon_s, fov)
        if model is None:
            model, self.provenance = load_checkpoint(checkpoint)
        else:
            self.provenance = {}
        self.model = model.eval()
        self.schedule = DDPMSchedule.make(model.config.diffusion_steps, model.config.schedule)
        self.guidance = guidance if guidance is not None else GuidanceConfig()
        self.threads = threads
        steps = round(horizon_s / model.config.dt_s)
        if steps != model.config.horizon_steps:
            raise ValueError(f"DiffusionGenerator: horizon_s {horizon_s} gives {steps} steps, the model predicts "
                             f"{model.config.horizon_steps}")
        self._drivable: tuple[Any, DrivableArea] | None = None

    def record(self) -> dict[str, Any]:
        """What the samples depend on: guidance weights, schedule and checkpoint provenance."""
        return {"guidance": dataclasses.asdict(self.guidance), "diffusion_steps": self.schedule.num_steps,
                "schedule": self.model.config.schedule, "checkpoint": self.provenance}

    def drivable_area(self, scenario: Scenario) -> DrivableArea:
        if self._drivable is None or self._drivable[0] is not scenario.road_map:
            self._drivable = (scenario.road_map, build_drivable_area(scenario.road_map))
        return self._drivable[1]

    def _torch_generator(self, rng: np.random.Generator) -> torch.Generator:
        return torch.Generator().manual_seed(int(rng.integers(0, 2**62)))

    def _futures(self, scenario: Scenario, ego_index: int, step: int, initial_world: np.ndarray,
                 contexts: list[Context], num_samples: int, rng: np.random.Generator,
                 exclude: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B, S, T + 1, 2) positions, (B, S, T + 1) yaw, (B, S, T + 1, 2) velocity."""
        config = self.model.config
        previous = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        try:
            targets = _guidance_targets(scenario, ego_index, step, config.horizon_steps, self.drivable_area(scenario),
                                        exclude)
            ctx = Context.stack(contexts).tensors()
            initial = torch.as_tensor(initial_world, dtype=torch.float32)
            controls = sample_controls(self.model, self.schedule, ctx, initial, num_samples,
                                       self._torch_generator(rng), self.guidance, targets)  # (B, S, T, 2)
            b = initial.shape[0]
            with torch.no_grad():
                states = bicycle_rollout(initial.repeat_interleave(num_samples, 0).double(),
                                         controls.reshape(b * num_samples, -1, 2).double(), config.dt_s)
        finally:
            torch.set_num_threads(previous)
        states = states.reshape(b, num_samples, -1, 4).numpy()
        yaw, speed = states[..., 2], states[..., 3]
        vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], axis=-1)
        return states[..., :2], yaw, vel

    def generate(self, scenario: Scenario, ego_index: int, initial_states: Sequence[InitialState],
                 num_samples: int, rng: np.random.Generator) -> tuple[HiddenAgent, ...]:
        if not initial_states:
            return ()
        config = self.model.config
        contexts = [build_context(scenario, s.step, s.xy_m, s.yaw_rad, s.speed_mps, config) for s in initial_states]
        initial = np.array([[s.xy_m[0], s.xy_m[1], s.yaw_rad, s.speed_mps] for s in initial_states])
        step = initial_states[0].step
        if any(s.step != step for s in initial_states):
            raise ValueError("DiffusionGenerator: initial states must share one step")
        xy, yaw, vel = self._futures(scenario, ego_index, step, initial, contexts, num_samples, rng)
        t = self.times_s(scenario)
        ids = fresh_agent_ids(scenario, len(initial_states))
        weights = np.full(num_samples, 1.0 / num_samples)
        agents = []
        firsts = self._first_visible(scenario, ego_index, step, xy, yaw,
                                     [(s.length_m, s.width_m) for s in initial_states])
        for i, state in enumerate(initial_states):
            first = firsts[i]
            agents.append(HiddenAgent(agent_id=int(ids[i]), initial=state, t_s=t, xy_m=xy[i], yaw_rad=yaw[i],
                                      vel_mps=vel[i], weights=weights, source="diffusion", first_visible_step=first,
                                      start_step=step, length_m=state.length_m, width_m=state.width_m))
        return tuple(agents)

    def _first_visible(self, scenario: Scenario, ego_index: int, step: int, xy: np.ndarray, yaw: np.ndarray,
                       sizes: list[tuple[float, float]]) -> np.ndarray:
        """(B, S) first-visible steps, one ``first_visible_steps`` call per box size (usually one)."""
        b, s = yaw.shape[:2]
        out = np.full((b, s), -1, np.int64)
        for size in sorted(set(sizes)):
            rows = [i for i, z in enumerate(sizes) if z == size]
            flat = first_visible_steps(scenario, ego_index, step, xy[rows].reshape(len(rows) * s, -1, 2),
                                       yaw[rows].reshape(len(rows) * s, -1), size[0], size[1], fov=self.fov)
            out[rows] = flat.reshape(len(rows), s)
        return out

    def logged_futures(self, scenario: Scenario, ego_index: int, tracks_: Sequence[int], step: int, num_samples: int,
                       rng: np.random.Generator) -> tuple[HiddenAgent, ...]:
        """S futures of logged agents, conditioned on their observed 1.1 s history (the labels' multimodal
        distributions of "all traffic participants"); guidance is left to the caller's ``guidance``."""
        tracks = scenario.tracks
        rows = [a for a in tracks_ if tracks.valid[a, step]]
        if not rows:
            return ()
        config = self.model.config
        contexts = [build_context(scenario, step, tracks.xy_m[a, step], float(tracks.yaw_rad[a, step]),
                                  float(tracks.speed_mps[a, step]), config, target_track=a) for a in rows]
        initial = np.array([[*tracks.xy_m[a, step], tracks.yaw_rad[a, step], tracks.speed_mps[a, step]] for a in rows])
        xy, yaw, vel = self._futures(scenario, ego_index, step, initial, contexts, num_samples, rng, exclude=rows)
        t = self.times_s(scenario)
        out = []
        for i, a in enumerate(rows):
            size = tracks.box_size_m(step)[a]
            first = first_visible_steps(scenario, ego_index, step, xy[i], yaw[i], float(size[0]), float(size[1]),
                                        fov=self.fov, exclude=(a,))
            out.append(HiddenAgent(agent_id=int(tracks.ids[a]), initial=None, t_s=t, xy_m=xy[i], yaw_rad=yaw[i],
                                   vel_mps=vel[i], weights=np.full(num_samples, 1.0 / num_samples),
                                   source="diffusion", first_visible_step=first, start_step=step,
                                   length_m=max(float(size[0]), 0.1), width_m=max(float(size[1]), 0.1)))
        return tuple(out)


# --------------------------------------------------------------------------------------------
# Training data and training
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeneratorTrainConfig:
    """One training run. Presets: ``default`` (CPU minutes) and ``paper`` (lr 2e-4, batch 6, 16 epochs, MSE).

    Attributes:
        lr: AdamW learning rate.
        batch_size: examples per step.
        epochs: passes over the training set.
        seed: torch and split seed.
        validation_every: hold out scenes whose index % this == 0 (0: none).
        history_dropout: probability that a training target keeps only its current state (the condition
            a sampled hidden agent has), so one model serves hidden and logged agents.
        model: the network's config.
    """

    lr: float = 1e-3
    batch_size: int = 64
    epochs: int = 40
    seed: int = 0
    validation_every: int = 8
    history_dropout: float = 0.5
    model: DiffusionConfig = field(default_factory=DiffusionConfig)


PRESETS = {
    "default": GeneratorTrainConfig(),
    "paper": GeneratorTrainConfig(lr=2e-4, batch_size=6, epochs=16),
}


@dataclass(frozen=True, eq=False)
class Examples:
    """Training examples: contexts (B targets), clean normalised controls (B, T, 2), scene index (B,)."""

    context: Context
    controls: np.ndarray
    scene: np.ndarray


def training_examples(scenarios: Sequence[Scenario], config: DiffusionConfig, step: int | None = None) -> Examples:
    """Every vehicle valid over the history and the horizon from ``step`` (default: history_steps - 1)."""
    step = config.history_steps - 1 if step is None else step
    contexts, controls, scene = [], [], []
    for index, scenario in enumerate(scenarios):
        tracks = scenario.tracks
        for a in range(tracks.num_agents):
            if tracks.object_type[a] != ObjectType.VEHICLE or step - config.history_steps + 1 < 0:
                continue
            if not tracks.valid[a, step - config.history_steps + 1:step + 1].all():
                continue
            u = logged_controls(scenario, a, step, config)
            if u is None:
                continue
            contexts.append(build_context(scenario, step, tracks.xy_m[a, step], float(tracks.yaw_rad[a, step]),
                                          float(tracks.speed_mps[a, step]), config, target_track=a))
            controls.append(normalise_controls(u, config))
            scene.append(index)
    if not contexts:
        raise ValueError("training_examples: no vehicle is valid over the history and horizon in these scenes")
    return Examples(Context.stack(contexts), np.stack(controls).astype(np.float32), np.array(scene))


def _subset(examples: Examples, rows: np.ndarray) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    ctx = {f.name: torch.as_tensor(getattr(examples.context, f.name)[rows]) for f in dataclasses.fields(Context)}
    return ctx, torch.as_tensor(examples.controls[rows])


def train_generator(scenarios: Sequence[Scenario], config: GeneratorTrainConfig, progress: bool = True,
                    out_png: str | Path | None = None) -> tuple[ControlDiffusion, dict[str, Any]]:
    """Train the denoiser on the scenes' vehicle trajectories; returns the model and its provenance."""
    torch.manual_seed(config.seed)
    examples = training_examples(scenarios, config.model)
    held_out = (examples.scene % config.validation_every == 0) if config.validation_every else \
        np.zeros(examples.scene.shape, bool)
    if held_out.all():
        held_out[:] = False
    train_rows, val_rows = np.flatnonzero(~held_out), np.flatnonzero(held_out)
    model = ControlDiffusion(config.model)
    schedule = DDPMSchedule.make(config.model.diffusion_steps, config.model.schedule)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr)
    generator = torch.Generator().manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    history: dict[str, list[float]] = {"train_loss": [], "val_loss": []}
    epochs = range(config.epochs)
    if progress:
        from tqdm import tqdm

        epochs = tqdm(epochs, desc="train generator", unit="epoch")
    for _ in epochs:
        model.train()
        order = rng.permutation(train_rows)
        losses = []
        for lo in range(0, order.size, config.batch_size):
            ctx, u0 = _subset(examples, order[lo:lo + config.batch_size])
            drop = torch.as_tensor(rng.random(u0.shape[0]) < config.history_dropout)
            target = ctx["target"].clone()
            target[drop, :-1] = 0.0  # keep only the current state
            ctx["target"] = target
            loss = diffusion_loss(model, schedule, ctx, u0, generator)
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimiser.step()
            losses.append(loss.item())
        history["train_loss"].append(float(np.mean(losses)))
        history["val_loss"].append(validation_loss(model, schedule, examples, val_rows, config.seed)
                                   if val_rows.size else float("nan"))
        if progress:
            epochs.set_postfix(train=f"{history['train_loss'][-1]:.4f}", val=f"{history['val_loss'][-1]:.4f}")
    model.eval()
    provenance = {"data_hash": tracks_digest(scenarios), "scenes": len(scenarios), "examples": int(examples.scene.size),
                  "train_examples": int(train_rows.size), "val_examples": int(val_rows.size), "seed": config.seed,
                  "epochs": config.epochs, "lr": config.lr, "batch_size": config.batch_size,
                  "history_dropout": config.history_dropout, "code_version": code_version(),
                  "train_loss": history["train_loss"], "val_loss": history["val_loss"]}
    from scenarios.provenance import RECORD_KEY, scenes_record

    val_scenes = set(examples.scene[val_rows].tolist())
    provenance[RECORD_KEY] = scenes_record([s for i, s in enumerate(scenarios) if i not in val_scenes],
                                           [s for i, s in enumerate(scenarios) if i in val_scenes])
    if out_png is not None:
        plot_losses(history, out_png)
    return model, provenance


def validation_loss(model: ControlDiffusion, schedule: DDPMSchedule, examples: Examples, rows: np.ndarray,
                    seed: int) -> float:
    """Mean MSE over ``rows`` with a fixed noise seed (comparable across epochs)."""
    model.eval()
    generator = torch.Generator().manual_seed(seed + 1)
    total, count = 0.0, 0
    with torch.no_grad():
        for lo in range(0, rows.size, 256):
            ctx, u0 = _subset(examples, rows[lo:lo + 256])
            total += float(diffusion_loss(model, schedule, ctx, u0, generator)) * u0.shape[0]
            count += u0.shape[0]
    return total / max(count, 1)


def plot_losses(history: dict[str, list[float]], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    epochs = np.arange(1, len(history["train_loss"]) + 1)
    ax.plot(epochs, history["train_loss"], label="train")
    if not all(math.isnan(v) for v in history["val_loss"]):
        ax.plot(epochs, history["val_loss"], label="validation (held-out scenes)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of clean controls (normalised)")
    ax.set_yscale("log")
    ax.legend()
    return save_figure(fig, path)


def provenance_json(provenance: dict[str, Any]) -> str:
    return json.dumps(provenance, indent=2, sort_keys=True)
