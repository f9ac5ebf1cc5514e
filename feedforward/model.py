"""The feed-forward Motion 3-to-4 network (Chen et al., "Motion 3-to-4", Sections 3.1-3.3).

Shape encoder: K learnable queries cross-attend (QK-norm) to Fourier-embedded surface points with normals
and colours, then self-attend. Per frame, the shape latents are joined by the frame's image patch tokens
(sinusoidal temporal and spatial embeddings); a learned reference-frame token marks frame 0; L blocks
alternate global attention (all frames' tokens together) and frame attention (each frame alone), all
with QK-norm. The decoder's per-vertex queries (the same point embedding, plus image features sampled
where the rest vertex projects into frame 0: "pixel-aligned evidence", DESIGN.md) cross-attend to their
frame's K motion tokens; an MLP head predicts the offset from the rest pose, zero-initialised so that an
untrained network is the static baseline (the official model predicts absolute positions; offsets were
chosen for the CPU training budget, see docs/network.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class NetworkConfig:
    width: int = 128
    """Token width d (the paper: 768)."""
    heads: int = 4
    """Attention heads."""
    shape_tokens: int = 32
    """K, learnable shape queries (the paper: 64)."""
    shape_layers: int = 2
    """Self-attention layers of the shape encoder (the paper: 4)."""
    blocks: int = 4
    """L, alternating global/frame attention blocks (the paper: 16)."""
    points: int = 1024
    """Surface points the shape encoder sees (the paper: 4096)."""
    fourier_freqs: int = 8
    """Fourier frequencies per axis of the point embedding."""
    image_size: int = 128
    """Side of the square input frames."""
    patch: int = 16
    """Patch side of the default image encoder (image_size / patch patches per side)."""
    image_encoder: str = "conv"
    """'conv' (small convolutional patch encoder, trained jointly) or 'dinov2' (frozen, local weights)."""
    dinov2_path: str = ""
    """Local DINOv2 weights (official state dict or a transformers Dinov2Model folder) for 'dinov2'."""
    frame_attention: bool = True
    """Ablation switch (supplementary Table 4)."""
    global_attention: bool = True
    """Ablation switch (supplementary Table 4)."""
    reference_token: bool = True
    """Ablation switch (supplementary Table 4)."""
    pixel_aligned: bool = True
    """Add frame-0 image features at each query's projection to the decoder queries."""
    frame_pixels: int = 0
    """Radius r: each query also reads a (2r+1)^2 grid of colours around its frame-0 projection in every
    frame (and their change from frame 0), direct local evidence of motion; 0 turns it off."""
    frame_pixel_spacing: float = 2.0
    """Spacing of that grid in pixels of the network's input size."""
    predict_offsets: bool = True
    """Predict offsets from the rest pose (zero-initialised head) instead of absolute positions."""
    decode_chunk: int = 4096
    """Vertices decoded per chunk."""
    window: int = 256
    """Frames per inference window (each window starts with frame 0)."""
    window_stride: int = 255
    """Stride between windows."""

    @classmethod
    def paper(cls) -> "NetworkConfig":
        """The paper's sizes: d = 768, K = 64, 4 shape layers, L = 16, 4096 points, DINOv2 ViT-B/14 at 224."""
        return cls(width=768, heads=12, shape_tokens=64, shape_layers=4, blocks=16, points=4096,
                   image_size=224, patch=14, image_encoder="dinov2")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "NetworkConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def sinusoidal(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sinusoidal embedding of (possibly fractional) positions. Shape: [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=positions.device, dtype=torch.float32) / half)
    angles = positions.float()[..., None] * freqs
    out = torch.cat([angles.sin(), angles.cos()], dim=-1)
    return F.pad(out, (0, dim - 2 * half))


class PointEmbed(nn.Module):
    """Fourier features of position plus normal and colour, projected to width d. [..., 9] -> [..., d]."""

    def __init__(self, width: int, freqs: int):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(freqs)) * math.pi, persistent=False)
        self.proj = nn.Linear(3 + 6 * freqs + 6, width)

    def forward(self, xyz: torch.Tensor, normals: torch.Tensor, colors: torch.Tensor) -> torch.Tensor:
        angles = xyz[..., None] * self.freqs  # [..., 3, F]
        fourier = torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)
        return self.proj(torch.cat([xyz, fourier, normals, colors], dim=-1))


class Attention(nn.Module):
    """Multi-head attention with QK-norm (RMS-normalised queries and keys, learned scale)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v = (nn.Linear(width, width) for _ in range(3))
        self.out = nn.Linear(width, width)
        self.q_norm = nn.RMSNorm(width // heads)
        self.k_norm = nn.RMSNorm(width // heads)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        context = x if context is None else context
        b, n, d = x.shape
        h = self.heads
        q = self.q_norm(self.q(x).view(b, n, h, d // h)).transpose(1, 2)
        k = self.k_norm(self.k(context).view(b, context.shape[1], h, d // h)).transpose(1, 2)
        v = self.v(context).view(b, context.shape[1], h, d // h).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class Block(nn.Module):
    """Pre-norm transformer block: (cross-)attention then MLP."""

    def __init__(self, width: int, heads: int, cross: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.norm_ctx = nn.LayerNorm(width) if cross else None
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        ctx = None if context is None else self.norm_ctx(context)
        x = x + self.attn(self.norm1(x), ctx)
        return x + self.mlp(self.norm2(x))


class CrossDecoder(nn.Module):
    """Per-vertex queries attend to their frame's K motion tokens; the query projection is computed once per
    vertex and shared by all frames (the decoder dominates inference time with many vertices and frames).

    Shape: queries [B, V, d], motion [B, T, K, d] -> [B, T, V, d]."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm_q, self.norm_ctx = nn.LayerNorm(width), nn.LayerNorm(width)
        self.q, self.k, self.v = (nn.Linear(width, width) for _ in range(3))
        self.q_norm, self.k_norm = nn.RMSNorm(width // heads), nn.RMSNorm(width // heads)
        self.out = nn.Linear(width, width)

    def forward(self, queries: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """queries [B, V, d] (shared by all frames) or [B, T, V, d] (per frame)."""
        per_frame = queries.ndim == 4
        b, v, d = queries.shape[0], queries.shape[-2], queries.shape[-1]
        t, k, h = motion.shape[1], motion.shape[2], self.heads
        tq = t if per_frame else 1
        q = self.q_norm(self.q(self.norm_q(queries)).view(b, tq, v, h, d // h)).permute(0, 1, 3, 2, 4)
        ctx = self.norm_ctx(motion)
        keys = self.k_norm(self.k(ctx).view(b, t, k, h, d // h)).permute(0, 1, 3, 2, 4)
        values = self.v(ctx).view(b, t, k, h, d // h).permute(0, 1, 3, 2, 4)
        y = F.scaled_dot_product_attention(q.expand(b, t, h, v, d // h), keys, values)  # [B, T, h, V, d/h]
        base = queries if per_frame else queries[:, None]
        return base + self.out(y.permute(0, 1, 3, 2, 4).reshape(b, t, v, d))


class ShapeEncoder(nn.Module):
    """K learnable queries cross-attend to the point tokens, then self-attention. [B, N, d] -> [B, K, d]."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(config.shape_tokens, config.width) * 0.02)
        self.cross = Block(config.width, config.heads, cross=True)
        self.layers = nn.ModuleList(Block(config.width, config.heads) for _ in range(config.shape_layers))

    def forward(self, point_tokens: torch.Tensor) -> torch.Tensor:
        x = self.cross(self.queries.expand(point_tokens.shape[0], -1, -1), point_tokens)
        for layer in self.layers:
            x = layer(x)
        return x


class ConvPatchEncoder(nn.Module):
    """The default image encoder: a small strided CNN to one token per patch, trained jointly.

    [B, 3, H, W] -> (tokens [B, P, d], feature map [B, d, H/patch, W/patch])."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        d = config.width
        layers, channels, size = [], 3, config.patch
        widths = [max(16, d // 4), max(32, d // 2), d, d]
        k = 0
        while size > 1:
            out = widths[min(k, len(widths) - 1)]
            layers += [nn.Conv2d(channels, out, 3, stride=2, padding=1), nn.GELU()]
            channels, size, k = out, size // 2, k + 1
        layers.append(nn.Conv2d(channels, d, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, images: torch.Tensor):
        fmap = self.net(images)
        return fmap.flatten(2).transpose(1, 2), fmap


class MotionNetwork(nn.Module):
    """Video frames + reference surface -> per-vertex positions in every frame."""

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        self.config = config
        d = config.width
        self.point_embed = PointEmbed(d, config.fourier_freqs)
        self.shape_encoder = ShapeEncoder(config)
        if config.image_encoder == "conv":
            self.image_encoder = ConvPatchEncoder(config)
        elif config.image_encoder == "dinov2":
            from .dinov2 import Dinov2Encoder

            self.image_encoder = Dinov2Encoder(config)
        else:
            raise ValueError(f"unknown image encoder {config.image_encoder!r}")
        self.reference = nn.Parameter(torch.zeros(d))
        self.token_type = nn.Parameter(torch.randn(2, d) * 0.02)  # shape latent / image patch
        self.global_blocks = nn.ModuleList(Block(d, config.heads) for _ in range(config.blocks // 2))
        self.frame_blocks = nn.ModuleList(Block(d, config.heads) for _ in range(config.blocks - config.blocks // 2))
        self.decoder = CrossDecoder(d, config.heads)
        self.pixel_proj = nn.Linear(d, d) if config.pixel_aligned else None
        samples = (2 * config.frame_pixels + 1) ** 2
        self.frame_pixel_proj = nn.Linear(6 * samples, d) if config.frame_pixels > 0 else None
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 3))
        if config.predict_offsets:
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)

    # --- encoding --------------------------------------------------------------------------------
    def encode(self, video: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, colors: torch.Tensor):
        """Motion tokens per frame and the frame-0 feature map.

        Shape: video [B, T, 3, H, W]; points, normals, colors [B, N, 3] (surface samples of the reference)
        -> (motion [B, T, K, d], fmap0 [B, d, h, w], frames [B, T, 3, S, S] resized to the input size)."""
        b, t = video.shape[:2]
        c = self.config
        shape = self.shape_encoder(self.point_embed(points, normals, colors))  # [B, K, d]
        frames = video.flatten(0, 1)
        if frames.shape[-1] != c.image_size or frames.shape[-2] != c.image_size:
            frames = F.interpolate(frames, size=(c.image_size, c.image_size), mode="bilinear", align_corners=False)
        patches, fmap = self.image_encoder(frames)  # [B*T, P, d]
        p = patches.shape[1]
        patches = patches.view(b, t, p, -1)
        side = int(round(math.sqrt(p)))
        ys, xs = torch.meshgrid(torch.arange(side, device=video.device), torch.arange(side, device=video.device),
                                indexing="ij")
        d = c.width
        spatial = torch.cat([sinusoidal(ys.flatten(), d // 2), sinusoidal(xs.flatten(), d - d // 2)], dim=-1)
        temporal = sinusoidal(torch.arange(t, device=video.device), d)  # [T, d]
        tokens = torch.cat([shape[:, None].expand(b, t, -1, -1) + self.token_type[0],
                            patches + spatial[:p] + self.token_type[1]], dim=2)  # [B, T, K + P, d]
        tokens = tokens + temporal[None, :, None]
        if c.reference_token:
            tokens = torch.cat([tokens[:, :1] + self.reference, tokens[:, 1:]], dim=1)
        n = tokens.shape[2]
        for k in range(max(len(self.global_blocks), len(self.frame_blocks))):
            if c.global_attention and k < len(self.global_blocks):
                tokens = self.global_blocks[k](tokens.reshape(b, t * n, d)).view(b, t, n, d)
            if c.frame_attention and k < len(self.frame_blocks):
                tokens = self.frame_blocks[k](tokens.reshape(b * t, n, d)).view(b, t, n, d)
        k_tokens = c.shape_tokens
        fmap0 = fmap.view(b, t, *fmap.shape[1:])[:, 0]
        return tokens[:, :, :k_tokens], fmap0, frames.view(b, t, *frames.shape[1:])

    # --- decoding --------------------------------------------------------------------------------
    def decode(self, motion: torch.Tensor, fmap0: torch.Tensor, vertices: torch.Tensor, normals: torch.Tensor,
               colors: torch.Tensor, uv: torch.Tensor | None = None, frames: torch.Tensor | None = None) -> torch.Tensor:
        """Positions of query vertices in every frame.

        Shape: motion [B, T, K, d]; vertices/normals/colors [B, V, 3] (rest pose); uv [B, V, 2] projections
        into frame 0 in [-1, 1] (x right, y down) or None -> [B, T, V, 3]."""
        out = []
        for start in range(0, vertices.shape[1], self.config.decode_chunk):
            sl = slice(start, start + self.config.decode_chunk)
            q = self.point_embed(vertices[:, sl], normals[:, sl], colors[:, sl])  # [B, v, d]
            if self.pixel_proj is not None and uv is not None:
                sampled = F.grid_sample(fmap0, uv[:, sl, None].to(fmap0.dtype), align_corners=False)  # [B, d, v, 1]
                q = q + self.pixel_proj(sampled[..., 0].transpose(1, 2))
            if self.frame_pixel_proj is not None and uv is not None and frames is not None:
                q = q[:, None] + self.frame_pixel_proj(self._frame_pixels(frames, uv[:, sl]))  # [B, T, v, d]
            delta = self.head(self.decoder(q, motion))  # [B, T, v, 3]
            out.append(vertices[:, None, sl] + delta if self.config.predict_offsets else delta)
        return torch.cat(out, dim=2)

    def _frame_pixels(self, frames: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """Colours around each query's frame-0 projection in every frame, and their change from frame 0.
        Shape: frames [B, T, 3, H, W], uv [B, v, 2] -> [B, T, v, 6 S]."""
        b, t = frames.shape[:2]
        r, size = self.config.frame_pixels, self.config.image_size
        steps = torch.arange(-r, r + 1, device=uv.device, dtype=uv.dtype) * (2 * self.config.frame_pixel_spacing / size)
        oy, ox = torch.meshgrid(steps, steps, indexing="ij")
        grid = uv[:, :, None] + torch.stack([ox.flatten(), oy.flatten()], dim=-1)  # [B, v, S, 2]
        grid = grid[:, None].expand(b, t, *grid.shape[1:]).flatten(0, 1)
        colours = F.grid_sample(frames.flatten(0, 1), grid.to(frames.dtype), align_corners=False)  # [B*T, 3, v, S]
        colours = colours.view(b, t, 3, grid.shape[1], -1).permute(0, 1, 3, 2, 4).flatten(-2)  # [B, T, v, 3S]
        return torch.cat([colours, colours - colours[:, :1]], dim=-1)

    def forward(self, video, points, point_normals, point_colors, vertices, normals, colors, uv=None):
        motion, fmap0, frames = self.encode(video, points, point_normals, point_colors)
        return self.decode(motion, fmap0, vertices, normals, colors, uv, frames)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
