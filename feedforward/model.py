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

from render.errors import InputError, check_integer_fields


def check_windows(window: int, stride: int) -> None:
    """Windows start with frame 0: a ValueError (an :class:`InputError`) unless ``window >= 2`` and
    ``1 <= stride <= window - 1``."""
    if window < 2 or not 1 <= stride <= window - 1:
        raise InputError(f"windows start with frame 0: need window >= 2 and 1 <= stride <= window - 1, "
                         f"got window {window}, stride {stride}")


IMAGE_ENCODERS = ("conv", "dinov2")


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
    global_motion: bool = True
    """A learned pose token per frame reads out the frame's rigid motion (rotation and translation about
    the reference surface's centroid, zero-initialised to the identity); the per-vertex offsets are then
    residuals in the moving body's frame. Per-frame rigid motion carries most of the displacement of the
    training data (docs/network.md)."""
    silhouette_moments: bool = True
    """With ``global_motion``: the pose token also gets the frame's foreground moments (area, centroid,
    second moments, and their change from frame 0; foreground = not the black background), direct
    evidence of where the object went."""
    pose_depth: bool = True
    """With ``global_motion``: the pose head predicts the translation along the input camera's axis (depth)
    too; false holds it at 0, so only the image-plane translation and the rotation are read out (one view
    sees depth only through the silhouette's size, which a deformation changes as well)."""
    decode_chunk: int = 4096
    """Vertices decoded per chunk."""
    window: int = 256
    """Frames per inference window (each window starts with frame 0)."""
    window_stride: int = 255
    """Stride between windows."""

    def __post_init__(self):
        bounds = {"width": (1, 8192), "heads": (1, 256), "shape_tokens": (1, 4096), "shape_layers": (1, 256),
                  "blocks": (1, 256), "points": (1, 10**6), "fourier_freqs": (0, 64), "image_size": (8, 2048),
                  "patch": (1, 2048), "frame_pixels": (0, 16), "decode_chunk": (1, 10**7), "window": (2, 10**5),
                  "window_stride": (1, 10**5)}
        check_integer_fields(self, bounds, lambda name: f"network {name}")
        if self.width % self.heads:
            raise InputError(f"network width {self.width} is not divisible by heads {self.heads}")
        if self.image_encoder not in IMAGE_ENCODERS:
            raise InputError(f"network image_encoder must be one of {', '.join(IMAGE_ENCODERS)}, "
                             f"got {self.image_encoder!r}")
        if self.image_encoder == "conv" and self.patch > self.image_size:
            raise InputError(f"network patch {self.patch} exceeds image_size {self.image_size}")
        if not (math.isfinite(self.frame_pixel_spacing) and self.frame_pixel_spacing > 0):
            raise InputError(f"network frame_pixel_spacing must be positive, got {self.frame_pixel_spacing}")
        check_windows(self.window, self.window_stride)

    @classmethod
    def paper(cls) -> "NetworkConfig":
        """The paper's sizes: d = 768, K = 64, 4 shape layers, L = 16, 4096 points, DINOv2 ViT-B/14 at 224."""
        return cls(width=768, heads=12, shape_tokens=64, shape_layers=4, blocks=16, points=4096,
                   image_size=224, patch=14, image_encoder="dinov2", global_motion=False, silhouette_moments=False)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "NetworkConfig":
        """The config a checkpoint stored; switches it predates take the value they had before they existed."""
        known = {f.name for f in fields(cls)}
        return cls(**(LEGACY_DEFAULTS | {k: v for k, v in data.items() if k in known}))


LEGACY_DEFAULTS = {"global_motion": False, "silhouette_moments": False}
"""Values of later switches for configs saved before them (they were off then)."""


def sinusoidal(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sinusoidal embedding of (possibly fractional) positions. Shape: [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=positions.device, dtype=torch.float32) / half)
    angles = positions.float()[..., None] * freqs
    out = torch.cat([angles.sin(), angles.cos()], dim=-1)
    return F.pad(out, (0, dim - 2 * half))


def rotation_6d(raw: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from the continuous 6D representation (Zhou et al. 2019), offset so that zeros give
    the identity: the two columns e_x + a, e_y + b, orthonormalised by Gram-Schmidt. [..., 6] -> [..., 3, 3]."""
    a = raw[..., :3] + raw.new_tensor([1.0, 0.0, 0.0])
    b = raw[..., 3:] + raw.new_tensor([0.0, 1.0, 0.0])
    x = F.normalize(a, dim=-1)
    y = F.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    return torch.stack([x, y, torch.cross(x, y, dim=-1)], dim=-1)


MOMENTS = 6
"""Foreground moments per frame: area, centroid x and y, second central moments xx, yy, xy."""
MOMENT_SCALE = (0.08, 0.07, 0.07, 0.035, 0.04, 0.009, 0.0135, 0.046, 0.049, 0.016, 0.021, 0.0082, 0.115)
"""Typical spread of each moment feature over training windows (standard deviations measured on 80 training
clips, docs/network.md): the features are divided by it so that the pose head sees unit-sized inputs (with
inputs of 0.01, AdamW at lr 4e-4 needs thousands of steps to grow the weights that read them)."""


def moment_features(frames: torch.Tensor, threshold: float = 0.05) -> torch.Tensor:
    """Foreground moments of every frame and their change from frame 0 (plus the log area ratio); the
    foreground is soft, min(1, max channel / threshold), on the black background of the input contract.
    Coordinates in [-1, 1] (x right, y down). Shape: [B, T, 3, H, W] -> [B, T, 2 * MOMENTS + 1]."""
    b, t, _, h, w = frames.shape
    fg = (frames.float().amax(dim=2) / threshold).clamp(0, 1)  # [B, T, H, W]
    ys = (torch.arange(h, device=frames.device, dtype=fg.dtype) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, device=frames.device, dtype=fg.dtype) + 0.5) / w * 2 - 1
    mass = fg.sum(dim=(2, 3)).clamp_min(1e-3)
    area = fg.mean(dim=(2, 3))
    cx = (fg * xs).sum(dim=(2, 3)) / mass
    cy = (fg * ys[:, None]).sum(dim=(2, 3)) / mass
    dx, dy = xs - cx[..., None, None], ys[:, None] - cy[..., None, None]
    sxx = (fg * dx * dx).sum(dim=(2, 3)) / mass
    syy = (fg * dy * dy).sum(dim=(2, 3)) / mass
    sxy = (fg * dx * dy).sum(dim=(2, 3)) / mass
    m = torch.stack([area, cx, cy, sxx, syy, sxy], dim=-1)  # [B, T, 6]
    log_ratio = torch.log((area + 1e-4) / (area[:, :1] + 1e-4))
    return torch.cat([m, m - m[:, :1], log_ratio[..., None]], dim=-1)


class Linear(nn.Linear):
    """``nn.Linear`` (the same parameters and state-dict keys) whose inference on the CPU is a matrix product
    followed by the bias added in place, 1.2-1.3 times faster here than the fused ``addmm`` that ``nn.Linear`` calls
    on the decoder's (frame, vertex) rows. For the decoder's input sizes (128, 150) the numbers are the same to the
    bit; for larger ones (273, 512) ``addmm`` adds the bias before the last block of its sum, so the encoder keeps
    ``nn.Linear`` (docs/network.md, "Decoding half the vertices")."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or x.device.type != "cpu" or self.bias is None or x.dim() < 2:
            return super().forward(x)
        out = torch.mm(x.reshape(-1, x.shape[-1]), self.weight.t())
        return out.add_(self.bias).view(*x.shape[:-1], self.out_features)


def _rms_normalized(x: torch.Tensor, eps: float) -> torch.Tensor:
    """x over its root mean square along the last axis: ``F.rms_norm``'s numbers to the bit here, 3-4 times faster on
    the CPU (PyTorch 2.13 takes a slow path for it)."""
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)


class RMSNorm(nn.RMSNorm):
    """``nn.RMSNorm`` over the last axis (the same parameters and state-dict keys) whose inference on the CPU is
    :func:`_rms_normalized` times the weight."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or x.device.type != "cpu" or len(self.normalized_shape) != 1:
            return super().forward(x)
        y = _rms_normalized(x, torch.finfo(x.dtype).eps if self.eps is None else self.eps)
        return y if self.weight is None else y * self.weight


CPU_DECODE_TOKENS = 12288
"""At inference on the CPU, the decoder takes at most ``decode_chunk`` vertices at once and at most this many
(vertex, frame) queries: 1024 vertices of a 12-frame clip. Chunks whose activations stay in the cache decode 1.3-1.5
times faster than chunks of 4096 vertices (docs/network.md, "Speed of the fast mode"); the result is the same."""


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
        self.q_norm = RMSNorm(width // heads)
        self.k_norm = RMSNorm(width // heads)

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
        self.q, self.k, self.v = (Linear(width, width) for _ in range(3))
        self.q_norm, self.k_norm = RMSNorm(width // heads), RMSNorm(width // heads)
        self.out = Linear(width, width)

    def forward(self, queries: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """queries [B, V, d] (shared by all frames) or [B, T, V, d] (per frame)."""
        per_frame = queries.ndim == 4
        b, v, d = queries.shape[0], queries.shape[-2], queries.shape[-1]
        t, k, h = motion.shape[1], motion.shape[2], self.heads
        tq = t if per_frame else 1
        base = queries if per_frame else queries[:, None]  # [B, T or 1, V, d]
        ctx = self.norm_ctx(motion)
        values = self.v(ctx).view(b, t, k, h, d // h)
        if not torch.is_grad_enabled():
            return self._infer(base, ctx, values)
        q = self.q_norm(self.q(self.norm_q(queries)).view(b, tq, v, h, d // h)).permute(0, 1, 3, 2, 4)
        keys = self.k_norm(self.k(ctx).view(b, t, k, h, d // h)).permute(0, 1, 3, 2, 4)
        y = F.scaled_dot_product_attention(q.expand(b, t, h, v, d // h), keys, values.permute(0, 1, 3, 2, 4))
        return base + self.out(y.permute(0, 1, 3, 2, 4).reshape(b, t, v, d))  # [B, T, V, d]

    def _infer(self, base: torch.Tensor, ctx: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """The same attention without gradients, rearranged for speed (the same numbers up to rounding; docs/network.md,
        "Speed of the fast mode"): the query's RMS-norm weight and the 1/sqrt(d/h) scale go to the few keys, the
        output projection to the values (out(sum_k p_k v_k) = sum_k p_k out(v_k)), the heads' scores come from one
        matrix product per frame and head, and the heads' weighted values are summed by one more. PyTorch's own
        attention takes its slow, unfused path here (few keys; queries shared across frames or permuted)."""
        b, tq, v, d = base.shape
        t, k, h, dh = ctx.shape[1], ctx.shape[2], self.heads, d // self.heads
        q = self.q(self.norm_q(base)).view(b, tq, v, h, dh)
        q = _rms_normalized(q, torch.finfo(q.dtype).eps if self.q_norm.eps is None else self.q_norm.eps)
        keys = self.k_norm(self.k(ctx).view(b, t, k, h, dh)) * (self.q_norm.weight * dh ** -0.5)
        projected = torch.einsum("btkhe,dhe->bthkd", values, self.out.weight.view(d, h, dh))  # [B, T, h, K, d]
        # per head: a quarter of the multiply-adds of one product with the heads' keys as a block-diagonal matrix, twice
        # as fast; the same bits for the shipped sizes (width 128, 4 heads, 32 keys) and the paper's (768, 12), not for
        # every size (64 and 4 heads with 8 keys differ by a float32 step)
        scores = torch.matmul(q.transpose(2, 3), keys.permute(0, 1, 3, 4, 2))  # [B, T, h, V, K]
        weights = scores.transpose(2, 3).reshape(-1, k).softmax(-1).view(b * t, v, h * k)  # (softmax: faster in 2-D)
        out = (base + self.out.bias).expand(b, t, v, d).contiguous().view(b * t, v, d)  # its own memory: added to in place
        return out.baddbmm_(weights, projected.reshape(b * t, h * k, d)).view(b, t, v, d)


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
        self.pixel_proj = Linear(d, d) if config.pixel_aligned else None
        samples = (2 * config.frame_pixels + 1) ** 2
        self.frame_pixel_proj = Linear(6 * samples, d) if config.frame_pixels > 0 else None
        self.head = nn.Sequential(nn.LayerNorm(d), Linear(d, d), nn.GELU(), Linear(d, 3))
        if config.predict_offsets:
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)
        if config.global_motion:
            if not config.predict_offsets:
                raise ValueError("global_motion needs predict_offsets (the offsets become body-frame residuals)")
            self.pose_token = nn.Parameter(torch.randn(d) * 0.02)
            moments = 2 * MOMENTS + 1 if config.silhouette_moments else 0
            self.pose_norm = nn.LayerNorm(d)
            self.pose_head = nn.Sequential(nn.Linear(d + moments, d), nn.GELU(), nn.Linear(d, 9))
            nn.init.zeros_(self.pose_head[-1].weight)
            nn.init.zeros_(self.pose_head[-1].bias)
            self.moment_proj = nn.Linear(moments, d) if moments else None
            self.register_buffer("moment_scale", torch.tensor(MOMENT_SCALE), persistent=False)
        else:
            if config.silhouette_moments:
                raise ValueError("silhouette_moments needs global_motion (they feed the pose token)")
            self.pose_token = self.pose_norm = self.pose_head = self.moment_proj = None

    # --- encoding --------------------------------------------------------------------------------
    def encode(self, video: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, colors: torch.Tensor):
        """Motion tokens per frame, the frame-0 feature map, the input frames and the per-frame rigid motion.

        Shape: video [B, T, 3, H, W]; points, normals, colors [B, N, 3] (surface samples of the reference)
        -> (motion [B, T, K, d], fmap0 [B, d, h, w], frames [B, T, 3, S, S] resized to the input size,
        pose: None, or (rotations [B, T, 3, 3], translations [B, T, 3], centroid [B, 3]))."""
        b, t = video.shape[:2]
        c = self.config
        shape = self.shape_encoder(self.point_embed(points, normals, colors))  # [B, K, d]
        frames = video.flatten(0, 1)
        if frames.shape[-1] != c.image_size or frames.shape[-2] != c.image_size:
            frames = F.interpolate(frames, size=(c.image_size, c.image_size), mode="bilinear", align_corners=False)
        patches, fmap = self.image_encoder(frames)  # [B*T, P, d]
        clip = frames.view(b, t, *frames.shape[1:])  # [B, T, 3, S, S]
        p = patches.shape[1]
        patches = patches.view(b, t, p, -1)
        side = int(round(math.sqrt(p)))
        ys, xs = torch.meshgrid(torch.arange(side, device=video.device), torch.arange(side, device=video.device),
                                indexing="ij")
        d = c.width
        spatial = torch.cat([sinusoidal(ys.flatten(), d // 2), sinusoidal(xs.flatten(), d - d // 2)], dim=-1)
        temporal = sinusoidal(torch.arange(t, device=video.device), d)  # [T, d]
        parts = [shape[:, None].expand(b, t, -1, -1) + self.token_type[0], patches + spatial[:p] + self.token_type[1]]
        moments = None
        if self.pose_token is not None:
            pose_in = self.pose_token.expand(b, t, 1, d)
            if self.moment_proj is not None:
                moments = moment_features(clip) / self.moment_scale
                pose_in = pose_in + self.moment_proj(moments)[:, :, None]
            parts.append(pose_in)
        tokens = torch.cat(parts, dim=2)  # [B, T, K + P (+ 1), d]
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
        pose = None
        if self.pose_head is not None:
            features = self.pose_norm(tokens[:, :, -1])
            if moments is not None:  # also straight to the head, past the attention blocks' LayerNorms
                features = torch.cat([features, moments.to(features.dtype)], dim=-1)
            with torch.autocast(video.device.type, enabled=False):  # the pose in fp32 (bf16 would round it)
                raw = self.pose_head(features.float())  # [B, T, 9]
            trans = raw[..., 6:]
            if not c.pose_depth:  # the network's input camera looks along -Z (render.camera.default_camera)
                trans = trans * trans.new_tensor([1.0, 1.0, 0.0])
            pose = (rotation_6d(raw[..., :6]), trans, points.mean(1).float())
        return tokens[:, :, :k_tokens], fmap0, clip, pose

    # --- decoding --------------------------------------------------------------------------------
    def decode(self, motion: torch.Tensor, fmap0: torch.Tensor, vertices: torch.Tensor, normals: torch.Tensor,
               colors: torch.Tensor, uv: torch.Tensor | None = None, frames: torch.Tensor | None = None,
               pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None, first: int = 0) -> torch.Tensor:
        """Positions of query vertices in every frame from ``first`` on (inference skips the reference frame 0,
        whose positions are the rest pose).

        Shape: motion [B, T, K, d]; vertices/normals/colors [B, V, 3] (rest pose); uv [B, V, 2] projections
        into frame 0 in [-1, 1] (x right, y down) or None; pose from ``encode`` -> [B, T - first, V, 3]."""
        if first:
            if first >= motion.shape[1]:
                return vertices.new_zeros(vertices.shape[0], 0, *vertices.shape[1:])
            motion = motion[:, first:]
            if pose is not None:
                pose = (pose[0][:, first:], pose[1][:, first:], pose[2])
        out = []
        chunk = self.config.decode_chunk
        if vertices.device.type == "cpu" and not torch.is_grad_enabled():  # inference: within CPU_DECODE_TOKENS
            chunk = min(chunk, max(1, CPU_DECODE_TOKENS // (motion.shape[1] * motion.shape[0])))
        for start in range(0, vertices.shape[1], chunk):
            sl = slice(start, start + chunk)
            q = self.point_embed(vertices[:, sl], normals[:, sl], colors[:, sl])  # [B, v, d]
            if self.pixel_proj is not None and uv is not None:
                sampled = F.grid_sample(fmap0, uv[:, sl, None].to(fmap0.dtype), align_corners=False)  # [B, d, v, 1]
                q = q + self.pixel_proj(sampled[..., 0].transpose(1, 2))
            if self.frame_pixel_proj is not None and uv is not None and frames is not None:
                q = q[:, None] + self.frame_pixel_proj(self._frame_pixels(frames, uv[:, sl], first))  # [B, T, v, d]
            delta = self.head(self.decoder(q, motion))  # [B, T, v, 3]
            if not self.config.predict_offsets:
                out.append(delta)
            elif pose is None:
                out.append(vertices[:, None, sl] + delta)
            else:  # R_t (x + delta - c) + c + t_t
                rot, trans, centre = pose
                local = vertices[:, None, sl].float() + delta.float() - centre[:, None, None]
                moved = (rot[:, :, None] * local[..., None, :]).sum(-1)  # elementwise: fp32 under autocast too
                out.append(moved + (centre[:, None] + trans)[:, :, None])
        return torch.cat(out, dim=2)

    def _frame_pixels(self, frames: torch.Tensor, uv: torch.Tensor, first: int = 0) -> torch.Tensor:
        """Colours around each query's frame-0 projection in every frame from ``first`` on, and their change from
        frame 0. Shape: frames [B, T, 3, H, W], uv [B, v, 2] -> [B, T - first, v, 6 S]."""
        b, t = frames.shape[:2]
        r, size = self.config.frame_pixels, self.config.image_size
        steps = torch.arange(-r, r + 1, device=uv.device, dtype=uv.dtype) * (2 * self.config.frame_pixel_spacing / size)
        oy, ox = torch.meshgrid(steps, steps, indexing="ij")
        grid = uv[:, :, None] + torch.stack([ox.flatten(), oy.flatten()], dim=-1)  # [B, v, S, 2]
        grid = grid[:, None].expand(b, t, *grid.shape[1:]).flatten(0, 1)
        colours = F.grid_sample(frames.flatten(0, 1), grid.to(frames.dtype), align_corners=False)  # [B*T, 3, v, S]
        colours = colours.view(b, t, 3, grid.shape[1], -1).permute(0, 1, 3, 2, 4).flatten(-2)  # [B, T, v, 3S]
        return torch.cat([colours[:, first:], colours[:, first:] - colours[:, :1]], dim=-1)

    def forward(self, video, points, point_normals, point_colors, vertices, normals, colors, uv=None,
                return_pose: bool = False, first: int = 0):
        """Positions [B, T - first, V, 3] (``decode``'s ``first``); with ``return_pose`` also ``encode``'s pose (None
        without global motion; all T frames)."""
        motion, fmap0, frames, pose = self.encode(video, points, point_normals, point_colors)
        positions = self.decode(motion, fmap0, vertices, normals, colors, uv, frames, pose, first)
        return (positions, pose) if return_pose else positions

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
