"""ConditionalUnet1D: the Diffusion Policy denoiser, a 1-D U-Net over the action sequence.

The sequence ``[B, T, C]`` (T = 16 waypoints, C = 10 action dims) is convolved along time.
Every residual block is conditioned by FiLM (a per-channel scale and bias) on one vector:
the diffusion step's sinusoidal embedding (through a small MLP) concatenated with the
flattened, normalised observations. The encoder halves T after each level but the last, the
decoder doubles it back and concatenates the encoder's features at the same resolution (skips).

Each block is conv(kernel 5) -> GroupNorm(8) -> Mish, twice, with the FiLM between the two
and a 1x1 convolution on the residual path where the channel count changes. The widths
are ``down_dims``; with T = 16 and three levels the bottleneck runs at T = 4.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["ConditionalUnet1D", "SinusoidalEmbedding", "count_parameters"]


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


class SinusoidalEmbedding(nn.Module):
    """Diffusion step ``k`` ``[B]`` -> ``[B, dim]``: sines and cosines of ``k`` at ``dim / 2``
    frequencies spaced geometrically from 1 to 1/10000 (the Transformer's positional code)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"embedding dim must be even and >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        angle = k.to(self.freqs.dtype)[:, None] * self.freqs[None, :]
        return torch.cat([angle.sin(), angle.cos()], dim=-1)


class _ConvNormMish(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, c_out), nn.Mish())


class _FiLMResidualBlock(nn.Module):
    """Two conv blocks; between them the features are scaled and shifted per channel by a
    linear map of the condition (FiLM); a residual connection around both."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.conv1 = _ConvNormMish(c_in, c_out, kernel_size, n_groups)
        self.conv2 = _ConvNormMish(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.conv1(x)
        scale, bias = self.film(cond).unsqueeze(-1).split(self.c_out, dim=1)
        h = self.conv2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Predicts the noise of a noisy action sequence.

    ``forward(sample [B, T, input_dim], timestep [B] or scalar, global_cond [B, global_cond_dim])
    -> [B, T, input_dim]``. ``T`` must be divisible by ``2 ** (len(down_dims) - 1)``; every
    width in ``down_dims`` by ``n_groups``.
    """

    def __init__(self, input_dim: int, global_cond_dim: int, *, down_dims: Sequence[int] = (64, 128, 256),
                 diffusion_step_embed_dim: int = 128, kernel_size: int = 5, n_groups: int = 8) -> None:
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        if not down_dims:
            raise ValueError("down_dims must name at least one width")
        bad = [d for d in down_dims if d < 1 or d % n_groups]
        if bad:
            raise ValueError(f"every width in down_dims must be a positive multiple of n_groups={n_groups}, "
                             f"got {down_dims}")
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd (same-length convolutions), got {kernel_size}")
        self.input_dim, self.global_cond_dim, self.down_dims = input_dim, global_cond_dim, down_dims
        dsed = diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(SinusoidalEmbedding(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(),
                                          nn.Linear(4 * dsed, dsed))
        cond_dim = dsed + global_cond_dim

        def block(c_in: int, c_out: int) -> _FiLMResidualBlock:
            return _FiLMResidualBlock(c_in, c_out, cond_dim, kernel_size, n_groups)

        widths = (input_dim, *down_dims)
        levels = list(zip(widths[:-1], widths[1:]))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            self.down.append(nn.ModuleList([
                block(c_in, c_out), block(c_out, c_out),
                nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # one decoder level per downsampling, deepest first: its input is the level below's
        # output beside the encoder's features at that resolution; each ends by doubling T
        # (the finest encoder level's features are not reused, as in Diffusion Policy)
        for c_in, c_out in reversed(levels[1:]):
            self.up.append(nn.ModuleList([
                block(2 * c_out, c_in), block(c_in, c_in),
                nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)]))
        self.head = nn.Sequential(_ConvNormMish(down_dims[0], down_dims[0], kernel_size, n_groups),
                                  nn.Conv1d(down_dims[0], input_dim, 1))
        self.n_down = len(levels) - 1

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int,
                global_cond: torch.Tensor) -> torch.Tensor:
        if sample.ndim != 3 or sample.shape[-1] != self.input_dim:
            raise ValueError(f"sample must be [B, T, {self.input_dim}], got {list(sample.shape)}")
        B, T = sample.shape[:2]
        if T % (2 ** self.n_down):
            raise ValueError(f"sequence length {T} is not divisible by 2**{self.n_down}")
        if global_cond.shape != (B, self.global_cond_dim):
            raise ValueError(f"global_cond must be [{B}, {self.global_cond_dim}], got {list(global_cond.shape)}")
        k = torch.as_tensor(timestep, device=sample.device)
        if k.ndim == 0:
            k = k.expand(B)
        cond = torch.cat([self.step_encoder(k), global_cond.to(sample.dtype)], dim=-1)
        x = sample.transpose(1, 2)  # [B, C, T]: convolve along time
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        skips.pop(0)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, cond), cond))
        return self.head(x).transpose(1, 2)
