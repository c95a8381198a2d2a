"""Multi-token Gaussian VAE for scene-scale LiDAR point clouds (docs/method.md section 3).

Reads top to bottom: the config, the per-frame normalisation, the building blocks (encoder,
pooler, posterior, decoder), the model, the loss and the parameter count by part.

Shapes: B frames, N input points, T latent tokens (32), D model width (256), L latent size per
token (32), P decoded points (8,000).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from cdmodels.errors import ConfigError
from cdmodels.nn.chamfer import chamfer_loss

KL_REDUCTIONS = ("mean", "sum")
# log sigma^2 is clamped before exp: exp(20) is a sigma of 2e4, far outside any useful posterior,
# and the clamp keeps one bad batch from producing inf in the KL (the usual latent-diffusion VAE
# bound).
LOGVAR_RANGE = (-30.0, 20.0)
# The posterior starts narrow (sigma = 0.05). Started at sigma = 1 (a zero bias), the weak KL of
# beta = 1e-3 never pulls it back: the decoder learns to work on latents drowned in unit noise,
# and decoding the posterior mean then fails (measured: 4 distinct shapes decoded from their means
# all came out as one blur). Narrow at the start, each frame's mean decodes to that frame.
LOGVAR_INIT = 2.0 * float(torch.log(torch.tensor(0.05)))


@dataclass(frozen=True)
class VAEConfig:
    """Architecture and loss of the VAE; the defaults are the paper configuration (7,107,523
    parameters)."""

    encoder_widths: tuple[int, ...] = (
        128,
        256,
        256,
    )  # residual point-MLP blocks; the last is the model width
    num_tokens: int = 32  # learned pooler queries = latent tokens
    latent_dim: int = 32  # per-token Gaussian size
    num_heads: int = 4
    ffn_hidden: int = 1024
    decoder_points: int = 8000  # learned point queries = decoded points
    decoder_blocks: int = 5
    beta: float = 1e-3  # weight of the KL term
    kl_reduction: str = (
        "mean"  # "mean": over the T*L latent numbers; "sum": the paper's formula (see docs/vae.md)
    )
    # Options for small runs (docs/vae.md, "Options that make a small decoder use its latent"); the
    # defaults are the paper's model.
    sensor_radius: float = 0.0  # > 0: divide by this fixed radius (m), no centring; 0: per frame
    fourier_frequencies: int = 0  # > 0: sin/cos of 2^k pi x, k < F, beside x, y, z per point
    # > 0: local latent. Token t summarises the points of azimuth sector t * S // T, and decoded
    # point p reads only the tokens of sector p * S // P.
    sectors: int = 0
    # Free bits (Kingma et al. 2016): each latent number's KL, averaged over the batch, counts in
    # the loss only above this many nats; below it the posterior may carry information for free.
    free_bits: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "num_tokens",
            "latent_dim",
            "num_heads",
            "ffn_hidden",
            "decoder_points",
            "decoder_blocks",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"model.{name} = {getattr(self, name)}: must be >= 1")
        if not self.encoder_widths or min(self.encoder_widths) < 1:
            raise ConfigError(
                f"model.encoder_widths = {list(self.encoder_widths)}: give one or more positive "
                "widths"
            )
        if self.width % self.num_heads:
            raise ConfigError(
                f"model.num_heads = {self.num_heads}: must divide the model width {self.width}"
            )
        if self.beta < 0:
            raise ConfigError(f"model.beta = {self.beta}: must be >= 0")
        if self.free_bits < 0:
            raise ConfigError(f"model.free_bits = {self.free_bits}: nats per number, must be >= 0")
        if self.sensor_radius < 0:
            raise ConfigError(
                f"model.sensor_radius = {self.sensor_radius}: give a radius in metres (> 0), or 0 "
                "for the per-frame normalisation"
            )
        if self.fourier_frequencies < 0:
            raise ConfigError(
                f"model.fourier_frequencies = {self.fourier_frequencies}: must be >= 0"
            )
        if self.sectors < 0 or (self.sectors and self.num_tokens % self.sectors):
            raise ConfigError(
                f"model.sectors = {self.sectors}: must be 0 (one latent for the whole frame) or "
                f"divide model.num_tokens = {self.num_tokens}"
            )
        if self.kl_reduction not in KL_REDUCTIONS:
            raise ConfigError(
                f"model.kl_reduction = {self.kl_reduction!r}: choose one of "
                f"{', '.join(KL_REDUCTIONS)}"
            )

    @property
    def width(self) -> int:
        return self.encoder_widths[-1]

    @property
    def latent_shape(self) -> tuple[int, int]:
        return (self.num_tokens, self.latent_dim)


PRESETS: dict[str, VAEConfig] = {
    "paper": VAEConfig(),
    # Tests: the same architecture, a few thousand times cheaper.
    "small": VAEConfig(
        encoder_widths=(32, 64, 64),
        num_tokens=8,
        latent_dim=8,
        ffn_hidden=128,
        decoder_points=512,
        decoder_blocks=2,
    ),
    # A short CPU run on synthetic shards (make demo).
    "demo": VAEConfig(
        encoder_widths=(64, 128, 128),
        num_tokens=16,
        latent_dim=16,
        ffn_hidden=256,
        decoder_points=1024,
        decoder_blocks=3,
    ),
}


def preset(name: str) -> VAEConfig:
    if name not in PRESETS:
        raise ConfigError(
            f"VAE preset {name!r}: choose one of {', '.join(PRESETS)} or give a TOML file"
        )
    return PRESETS[name]


# ---------------------------------------------------------------------------------------------
# Per-frame normalisation: mean-centred, divided by the largest absolute coordinate (one isotropic
# scale, so the cloud fits [-1, 1]^3 and its shape is unchanged).


@dataclass(frozen=True)
class Normalization:
    center: torch.Tensor  # (B, 1, 3)
    scale: torch.Tensor  # (B, 1, 1)


def normalize(points: torch.Tensor) -> tuple[torch.Tensor, Normalization]:
    """(B, N, 3) metres -> (B, N, 3) in [-1, 1] and the transform that undoes it."""
    center = points.mean(dim=1, keepdim=True)  # (B, 1, 3)
    centered = points - center
    scale = centered.abs().amax(dim=(1, 2), keepdim=True).clamp_min(1e-6)  # (B, 1, 1)
    return centered / scale, Normalization(center, scale)


def normalize_sensor(points: torch.Tensor, radius: float) -> tuple[torch.Tensor, Normalization]:
    """(B, N, 3) metres in the sensor frame -> divided by a fixed ``radius``, not centred: every
    frame keeps where its points are about the sensor (the per-frame centring and scaling make
    the frames of one street alike)."""
    center = points.new_zeros(points.shape[0], 1, 3)
    scale = points.new_full((points.shape[0], 1, 1), radius)
    return points / radius, Normalization(center, scale)


def denormalize(points: torch.Tensor, norm: Normalization) -> torch.Tensor:
    """(B, P, 3) in normalised units -> metres."""
    return points * norm.scale + norm.center


# ---------------------------------------------------------------------------------------------
# Building blocks


class ResidualMLPBlock(nn.Module):
    """Per point: Linear-LN-GELU-Linear-LN, plus the input (through a Linear where the width
    changes), then GELU."""

    def __init__(self, width_in: int, width_out: int):
        super().__init__()
        self.fc1 = nn.Linear(width_in, width_out)
        self.norm1 = nn.LayerNorm(width_out)
        self.fc2 = nn.Linear(width_out, width_out)
        self.norm2 = nn.LayerNorm(width_out)
        self.skip = nn.Linear(width_in, width_out) if width_in != width_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm2(self.fc2(F.gelu(self.norm1(self.fc1(x)))))
        return F.gelu(h + self.skip(x))


class CrossAttention(nn.Module):
    """Multi-head attention of queries (B, Q, D) over a context (B, K, D); q, k, v and output
    projections of D."""

    def __init__(self, width: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.query = nn.Linear(width, width)
        self.key = nn.Linear(width, width)
        self.value = nn.Linear(width, width)
        self.proj = nn.Linear(width, width)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, bias: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``bias``: (B, 1, Q, K), added to the attention logits (a mask of large negatives)."""
        B, Q, D = x.shape
        K = context.shape[1]
        H = self.num_heads
        q = self.query(x).view(B, Q, H, D // H).transpose(1, 2)  # (B, H, Q, D/H)
        k = self.key(context).view(B, K, H, D // H).transpose(1, 2)  # (B, H, K, D/H)
        v = self.value(context).view(B, K, H, D // H).transpose(1, 2)
        if bias is not None:
            bias = bias.to(q.dtype)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # (B, H, Q, D/H)
        return self.proj(y.transpose(1, 2).reshape(B, Q, D))


class FeedForward(nn.Module):
    """Pre-LN FFN D -> hidden -> D with GELU, added to its input."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, hidden)
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(F.gelu(self.fc1(self.norm(x))))


class CrossAttentionBlock(nn.Module):
    """Pre-LN cross-attention (LayerNorm on the queries and on the context) with a residual from the
    queries, then the FFN."""

    def __init__(self, width: int, num_heads: int, ffn_hidden: int):
        super().__init__()
        self.query_norm = nn.LayerNorm(width)
        self.context_norm = nn.LayerNorm(width)
        self.attention = CrossAttention(width, num_heads)
        self.ffn = FeedForward(width, ffn_hidden)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, bias: torch.Tensor | None = None
    ) -> torch.Tensor:
        x = x + self.attention(self.query_norm(x), self.context_norm(context), bias)
        return self.ffn(x)


def fourier_features(points: torch.Tensor, frequencies: int) -> torch.Tensor:
    """(..., 3) -> (..., 3 + 6F): the coordinates, then sin and cos of 2^k pi x for k < F (NeRF's
    positional encoding): a per-point MLP on raw coordinates resolves only coarse shapes."""
    if frequencies == 0:
        return points
    bands = (2.0 ** torch.arange(frequencies, device=points.device, dtype=points.dtype)) * torch.pi
    angles = (points.unsqueeze(-1) * bands).flatten(-2)  # (..., 3F)
    return torch.cat([points, angles.sin(), angles.cos()], dim=-1)


class PointEncoder(nn.Module):
    """(B, N, 3) -> (B, N, D): the residual point MLP, each point on its own (on its Fourier
    features where ``frequencies`` > 0)."""

    def __init__(self, widths: tuple[int, ...], frequencies: int = 0):
        super().__init__()
        self.frequencies = frequencies
        ins = (3 + 6 * frequencies, *widths[:-1])
        self.blocks = nn.Sequential(*(ResidualMLPBlock(a, b) for a, b in zip(ins, widths)))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.blocks(fourier_features(points, self.frequencies))


# Logit bias that keeps a pooler query off the points outside its sector: exp(-1e4) is 0 in
# float32 and bf16, and a sector without points falls back to attending to all points evenly.
OUTSIDE_SECTOR = -1e4


def sector_bias(points: torch.Tensor, num_tokens: int, sectors: int) -> torch.Tensor:
    """(B, N, 3) normalised points -> (B, 1, T, N) attention bias: token t sees only the points
    whose azimuth about the origin (the sensor, or the frame's centre) lies in sector t * S // T of
    S equal sectors."""
    azimuth = torch.atan2(points[..., 1], points[..., 0])  # (B, N) in [-pi, pi]
    sector = ((azimuth + torch.pi) / (2 * torch.pi) * sectors).long().clamp_(0, sectors - 1)
    token_sector = torch.arange(num_tokens, device=points.device) * sectors // num_tokens  # (T,)
    inside = sector.unsqueeze(1) == token_sector.view(1, -1, 1)  # (B, T, N)
    bias = torch.where(inside, 0.0, OUTSIDE_SECTOR).to(points.dtype)
    return bias.unsqueeze(1)


class TokenPooler(nn.Module):
    """(B, N, D) point features -> (B, T, D) tokens: T learned queries attend over the points (with
    ``sectors``, each over its azimuth sector only: local pooling)."""

    def __init__(self, config: VAEConfig):
        super().__init__()
        self.sectors = config.sectors
        self.queries = nn.Parameter(torch.randn(config.num_tokens, config.width) * 0.02)
        self.block = CrossAttentionBlock(config.width, config.num_heads, config.ffn_hidden)

    def forward(self, features: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        queries = self.queries.expand(features.shape[0], -1, -1)  # (B, T, D)
        bias = None
        if self.sectors:
            bias = sector_bias(points.float(), queries.shape[1], self.sectors)
        return self.block(queries, features, bias)


class GaussianPosterior(nn.Module):
    """(B, T, D) tokens -> mu, log sigma^2, each (B, T, L)."""

    def __init__(self, config: VAEConfig):
        super().__init__()
        self.mu = nn.Linear(config.width, config.latent_dim)
        self.logvar = nn.Linear(config.width, config.latent_dim)
        nn.init.constant_(self.logvar.bias, LOGVAR_INIT)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mu(tokens), self.logvar(tokens).clamp(*LOGVAR_RANGE)


def reparameterize(
    mu: torch.Tensor, logvar: torch.Tensor, noise: torch.Tensor | None = None
) -> torch.Tensor:
    """z = mu + sigma * eps with sigma = exp(1/2 log sigma^2), eps ~ N(0, I) unless given."""
    if noise is None:
        noise = torch.randn_like(mu)
    return mu + torch.exp(0.5 * logvar) * noise


class PointDecoder(nn.Module):
    """(B, T, L) latent -> (B, P, 3): P learned point queries cross-attend to the projected
    tokens."""

    def __init__(self, config: VAEConfig):
        super().__init__()
        self.latent_proj = nn.Linear(config.latent_dim, config.width)
        self.queries = nn.Parameter(torch.randn(config.decoder_points, config.width) * 0.02)
        self.blocks = nn.ModuleList(
            CrossAttentionBlock(config.width, config.num_heads, config.ffn_hidden)
            for _ in range(config.decoder_blocks)
        )
        self.head_norm = nn.LayerNorm(config.width)
        self.head = nn.Linear(config.width, 3)
        self.sectors = config.sectors

    def sector_bias(self, points: int, tokens: int, device: torch.device) -> torch.Tensor | None:
        """(1, 1, P, T) attention bias keeping decoded point p on the tokens of its sector."""
        if not self.sectors:
            return None
        point_sector = torch.arange(points, device=device) * self.sectors // points
        token_sector = torch.arange(tokens, device=device) * self.sectors // tokens
        inside = point_sector.view(-1, 1) == token_sector.view(1, -1)
        return torch.where(inside, 0.0, OUTSIDE_SECTOR).view(1, 1, points, tokens)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        tokens = self.latent_proj(z)  # (B, T, D)
        x = self.queries.expand(z.shape[0], -1, -1)  # (B, P, D)
        bias = self.sector_bias(x.shape[1], tokens.shape[1], z.device)
        for block in self.blocks:
            x = block(x, tokens, bias)
        # The coordinates come out in float32 under autocast too: bf16 would round them to 2^-8 of
        # the
        # frame's scale (centimetres at 20 m) before the Chamfer loss sees them.
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self.head(self.head_norm(x.to(self.head.weight.dtype)))  # (B, P, 3)


# ---------------------------------------------------------------------------------------------
# The model


class VAE(nn.Module):
    """Works on normalised clouds (``forward``, ``encode``, ``decode``); ``reconstruct`` takes and
    returns metres."""

    def __init__(self, config: VAEConfig):
        super().__init__()
        self.config = config
        self.encoder = PointEncoder(config.encoder_widths, config.fourier_frequencies)
        self.pooler = TokenPooler(config)
        self.posterior = GaussianPosterior(config)
        self.decoder = PointDecoder(config)

    def normalize(self, points: torch.Tensor) -> tuple[torch.Tensor, Normalization]:
        """(B, N, 3) metres -> the coordinates the network sees, and the transform that undoes it:
        per frame (the paper's) or by the fixed ``sensor_radius``."""
        if self.config.sensor_radius > 0:
            return normalize_sensor(points, self.config.sensor_radius)
        return normalize(points)

    def encode(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3) normalised points -> posterior mu, log sigma^2, each (B, T, L)."""
        return self.posterior(self.pooler(self.encoder(points), points))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, T, L) latent -> (B, P, 3) normalised points."""
        return self.decoder(z)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Training pass on normalised points: a sampled latent decoded; returns (pred, mu,
        logvar)."""
        mu, logvar = self.encode(points)
        return self.decode(reparameterize(mu, logvar)), mu, logvar

    @torch.no_grad()
    def reconstruct(self, points: torch.Tensor, sample: bool = False) -> torch.Tensor:
        """(B, N, 3) metres -> (B, P, 3) metres, through the posterior mean (or a sample)."""
        normalized, norm = self.normalize(points)
        mu, logvar = self.encode(normalized)
        z = reparameterize(mu, logvar) if sample else mu
        return denormalize(self.decode(z).float(), norm)


# ---------------------------------------------------------------------------------------------
# Loss


def kl_per_number(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(0, 1)) of each latent number, (B, T, L)."""
    return -0.5 * (1.0 + logvar - mu.square() - logvar.exp())


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(0, I)) of (B, T, L) posteriors, one value per frame (B,).

    "sum": the paper's formula, summed over the T*L latent numbers; "mean": the same divided by T*L.
    """
    per_number = kl_per_number(mu, logvar)  # (B, T, L)
    per_frame = per_number.flatten(1).sum(dim=1)  # (B,)
    if reduction == "sum":
        return per_frame
    if reduction == "mean":
        return per_frame / per_number[0].numel()
    raise ValueError(f"kl reduction {reduction!r}: choose one of {', '.join(KL_REDUCTIONS)}")


def vae_loss(
    config: VAEConfig,
    pred: torch.Tensor,
    target: torch.Tensor,
    mu: torch.Tensor,
    logvar: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Squared Chamfer (normalised units) + beta * KL, both averaged over the batch; in float32
    under autocast too. With ``free_bits`` the KL term counts each latent number's batch-mean KL
    only above that floor; the logged ``kl`` is the KL itself."""
    chamfer = chamfer_loss(pred.float(), target.float())
    kl = kl_divergence(mu.float(), logvar.float(), config.kl_reduction).mean()
    kl_term = kl
    if config.free_bits > 0:
        per_number = kl_per_number(mu.float(), logvar.float()).mean(dim=0)  # (T, L)
        kl_term = per_number.clamp_min(config.free_bits).sum()
        if config.kl_reduction == "mean":
            kl_term = kl_term / per_number.numel()
    loss = chamfer + config.beta * kl_term
    return loss, {"chamfer": chamfer.detach(), "kl": kl.detach()}


# ---------------------------------------------------------------------------------------------
# Parameter count by part, built on the meta device (no memory allocated)


def parameter_counts(config: VAEConfig) -> dict[str, int]:
    with torch.device("meta"):
        model = VAE(config)

    def count(*modules: nn.Module | nn.Parameter) -> int:
        total = 0
        for m in modules:
            total += (
                m.numel() if isinstance(m, nn.Parameter) else sum(p.numel() for p in m.parameters())
            )
        return total

    parts = {
        "encoder": count(model.encoder),
        "pooler": count(model.pooler),
        "posterior": count(model.posterior),
        "latent_projection": count(model.decoder.latent_proj),
        "decoder_queries": count(model.decoder.queries),
        "decoder_blocks": count(model.decoder.blocks),
        "head": count(model.decoder.head_norm, model.decoder.head),
    }
    parts["total"] = sum(parts.values())
    return parts
