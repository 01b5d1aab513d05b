"""The occlusion risk predictor (paper, Occlusion Risk Prediction), in torch; its config beside it.

    f_fov    = MLP(FOV rays (angle, distance))                        (B, G, D)
    f_map    = pool_P(MLP_point(points)) + MLP_attr(lane type)        (B, L, D)
    f_fused  = CrossAttention(f_fov, f_map)                           (B, G, D)   (paper eq. f_fused)
    q        = MLP(A) + temporal encoding                             (B, N * F, D)
    y_risk   = MLP(TransformerDecoder(q, f_fused))                    (B, N, F)   (paper eq. y_risk)

trained with MSE against the anchor labels of ``risk.dataset``. The rays are grouped ``fov_group``
to a token (their angles are fixed by the sensor, so each group's angle enters as an embedding of its
centre angle plus the group's distances): ``fov_group = 1`` is one token per ray, the paper's layout.
The static map is encoded separately from the FOV (``encode_map``), so a caller may reuse it.

Only this module, ``risk.training`` and ``risk.learned`` import torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from risk.features import ANCHOR_DIM, NUM_POLYLINE_KINDS, POINT_DIM, FeatureConfig


@dataclass(frozen=True)
class PredictorConfig:
    """Network sizes (the inputs' sizes come from the ``FeatureConfig`` it is built with).

    Attributes:
        d_model: D, the width of every token.
        num_heads: attention heads (divides ``d_model``).
        decoder_layers: layers of the anchor-query transformer decoder.
        fusion_layers: cross-attention blocks of FOV over map.
        fov_group: rays per FOV token (divides the ray count).
        ffn_mult: feed-forward width as a multiple of D.
        dropout: in the attention blocks.
    """

    d_model: int = 32
    num_heads: int = 2
    decoder_layers: int = 1
    fusion_layers: int = 1
    fov_group: int = 12
    ffn_mult: int = 2
    dropout: float = 0.0

    def __post_init__(self) -> None:
        for name in ("d_model", "num_heads", "decoder_layers", "fusion_layers", "fov_group", "ffn_mult"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"PredictorConfig.{name}: expected an int >= 1, got {value!r}")
        if self.d_model % self.num_heads:
            raise ValueError(f"PredictorConfig: num_heads {self.num_heads} does not divide d_model {self.d_model}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"PredictorConfig.dropout: expected [0, 1), got {self.dropout}")

    def to_dict(self) -> dict:
        return asdict(self)


PREDICTOR_PRESETS = {
    "default": PredictorConfig(),
    # The paper's sizes are not published; this is a Wayformer-like size whose one-thread eager latency
    # on this machine matches the 37-56 ms measurement.
    "paper": PredictorConfig(d_model=128, num_heads=8, decoder_layers=3, fusion_layers=2, fov_group=1, ffn_mult=4),
}


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


class _CrossBlock(nn.Module):
    """Pre-norm cross-attention of queries over keys plus a feed-forward, both residual."""

    def __init__(self, d: int, heads: int, ffn: int, dropout: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d)
        self.attention = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = _mlp(d, ffn, d)

    def forward(self, query: torch.Tensor, memory: torch.Tensor, memory_pad: torch.Tensor) -> torch.Tensor:
        kv = self.norm_kv(memory)
        attended, _ = self.attention(self.norm_q(query), kv, kv, key_padding_mask=memory_pad, need_weights=False)
        query = query + attended
        return query + self.ff(self.norm_ff(query))


class RiskPredictor(nn.Module):
    """FOV + map encoder, anchor-query decoder; ``forward`` returns (B, N, F) risk in [0, 1]."""

    def __init__(self, config: PredictorConfig, features: FeatureConfig) -> None:
        super().__init__()
        if features.num_rays % config.fov_group:
            raise ValueError(f"PredictorConfig.fov_group {config.fov_group} does not divide the "
                             f"{features.num_rays} rays")
        self.config, self.features = config, features
        d, ffn = config.d_model, config.d_model * config.ffn_mult
        groups = features.num_rays // config.fov_group
        # FOV: each token holds its rays' distances and the (cos, sin) of its centre angle.
        rays = torch.arange(features.num_rays, dtype=torch.float64)
        offsets = -0.5 * features.fov_rad + features.fov_rad * (rays + 0.5) / features.num_rays  # FovConfig's
        centre = offsets.view(groups, config.fov_group).mean(dim=1).float()  # (G,) [rad] relative to heading
        self.register_buffer("fov_angle", torch.stack([torch.cos(centre), torch.sin(centre)], dim=1))  # (G, 2)
        self.fov_mlp = _mlp(config.fov_group + 2, ffn, d)
        # Map: a point MLP max-pooled over the P points, plus an attribute (kind) embedding MLP.
        self.point_mlp = _mlp(POINT_DIM, ffn, d)
        self.kind_mlp = _mlp(NUM_POLYLINE_KINDS, d, d)
        self.null_map = nn.Parameter(torch.zeros(1, 1, d))  # always-present token: a map may be empty
        self.fusion = nn.ModuleList(_CrossBlock(d, config.num_heads, ffn, config.dropout)
                                    for _ in range(config.fusion_layers))
        # Queries: anchors through an MLP plus a learned temporal encoding per future step.
        self.anchor_mlp = _mlp(ANCHOR_DIM, ffn, d)
        self.time_embedding = nn.Parameter(0.02 * torch.randn(features.num_future, d))  # (F, D)
        layer = nn.TransformerDecoderLayer(d, config.num_heads, ffn, config.dropout, batch_first=True,
                                           norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, config.decoder_layers)
        self.head = nn.Sequential(nn.LayerNorm(d), _mlp(d, d, 1))

    def encode_map(self, polylines: torch.Tensor, kind: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor,
                                                                                                   torch.Tensor]:
        """f_map (B, L + 1, D) and its padding mask (B, L + 1) (True = absent), the null token first.

        Args:
            polylines: (B, L, P, POINT_DIM); kind: (B, L) int64; mask: (B, L) bool (True = present).
        """
        points = self.point_mlp(polylines)  # (B, L, P, D)
        # Without autograd (inference, and the trace the planner runs) the max is amax: the same maxima without their
        # indices, about 15 % of the forward less on one thread. Training keeps max(dim), whose gradient goes to one
        # point of a tie where amax would split it.
        pooled = points.max(dim=2).values if torch.is_grad_enabled() else points.amax(dim=2)  # (B, L, D)
        one_hot = nn.functional.one_hot(kind, NUM_POLYLINE_KINDS).to(pooled.dtype)  # (B, L, K)
        f_map = pooled + self.kind_mlp(one_hot)  # (B, L, D)
        b = f_map.shape[0]
        f_map = torch.cat([self.null_map.expand(b, 1, -1), f_map], dim=1)  # (B, L + 1, D)
        pad = torch.cat([torch.zeros(b, 1, dtype=torch.bool, device=mask.device), ~mask], dim=1)  # (B, L + 1)
        return f_map, pad

    def encode_fov(self, fov: torch.Tensor) -> torch.Tensor:
        """f_fov (B, G, D) from ray distances (B, R)."""
        b = fov.shape[0]
        grouped = fov.view(b, -1, self.config.fov_group)  # (B, G, g)
        angle = self.fov_angle.unsqueeze(0).expand(b, -1, -1)  # (B, G, 2)
        return self.fov_mlp(torch.cat([grouped, angle], dim=-1))  # (B, G, D)

    def decode(self, f_fov: torch.Tensor, f_map: torch.Tensor, map_pad: torch.Tensor,
               anchors: torch.Tensor) -> torch.Tensor:
        """(B, N, F) risk from the encodings and the anchors (B, N, ANCHOR_DIM)."""
        fused = f_fov
        for block in self.fusion:
            fused = block(fused, f_map, map_pad)  # (B, G, D)
        b, n, _ = anchors.shape
        f = self.time_embedding.shape[0]
        queries = self.anchor_mlp(anchors).unsqueeze(2) + self.time_embedding.view(1, 1, f, -1)  # (B, N, F, D)
        decoded = self.decoder(queries.reshape(b, n * f, -1), fused)  # (B, N * F, D)
        return torch.sigmoid(self.head(decoded)).view(b, n, f)  # (B, N, F)

    def forward(self, fov: torch.Tensor, polylines: torch.Tensor, polyline_kind: torch.Tensor,
                polyline_mask: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        f_map, pad = self.encode_map(polylines, polyline_kind, polyline_mask)
        return self.decode(self.encode_fov(fov), f_map, pad, anchors)


def masked_mse(prediction: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the labelled entries (the paper's loss); 0 when none is labelled."""
    weight = mask.to(prediction.dtype)
    return ((prediction - labels) ** 2 * weight).sum() / weight.sum().clamp_min(1.0)
