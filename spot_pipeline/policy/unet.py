"""A conditional 1D temporal UNet: residual conv blocks over the horizon, each modulated by FiLM from a
global conditioning vector (diffusion step, observation, language, stage)."""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from spot_pipeline.policy.conv import Downsample1d, SameConv1d, Upsample1d, contiguous_grad


class StepEmbedding(nn.Module):
    """Sinusoidal features of the diffusion step, then an MLP."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))

    def forward(self, step: torch.Tensor) -> torch.Tensor:  # (B,) → (B, dim)
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=step.device) / (half - 1))
        angles = step.float()[:, None] * freqs[None]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


class ConvBlock(nn.Sequential):
    """Conv1d → GroupNorm → Mish, keeping the length (at most `length`, where given)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int, length: int | None = None) -> None:
        super().__init__(SameConv1d(c_in, c_out, kernel, length), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the conditioning scales and shifts the first one's output per channel."""

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int, length: int | None = None
    ) -> None:
        super().__init__()
        self.first = ConvBlock(c_in, c_out, kernel, groups, length)
        self.second = ConvBlock(c_out, c_out, kernel, groups, length)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = SameConv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:  # x (B, C, T), film (B, 2·C_out)
        scale, shift = film[:, :, None].chunk(2, dim=1)  # (B, C_out, 1) each
        h = self.first(x) * scale + shift
        return self.second(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Noise (or clean sample) prediction over a (B, T, D) trajectory given a (B, G) condition."""

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (128, 256, 384),
        kernel: int = 5,
        step_embed_dim: int = 128,
        groups: int = 8,
        horizon: int | None = None,
    ) -> None:
        """`horizon`: the one length it will see (then each level's convolutions keep only the taps
        that can touch its data); None: any length."""
        super().__init__()
        self.step_embedding = StepEmbedding(step_embed_dim)
        cond_dim = step_embed_dim + global_cond_dim
        dims = (action_dim, *down_dims)
        levels = list(itertools.pairwise(dims))

        def length(level: int) -> int | None:
            return None if horizon is None else max(horizon // 2**level, 1)

        def block(c_in: int, c_out: int, level: int) -> FiLMResBlock:
            return FiLMResBlock(c_in, c_out, cond_dim, kernel, groups, length(level))

        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            resample = nn.Identity() if last else Downsample1d(c_out)
            self.down.append(nn.ModuleList([block(c_in, c_out, i), block(c_out, c_out, i), resample]))
        bottom = len(levels) - 1
        self.mid = nn.ModuleList([block(dims[-1], dims[-1], bottom), block(dims[-1], dims[-1], bottom)])
        self.up = nn.ModuleList()
        for i, (c_in, c_out) in zip(range(bottom, 0, -1), reversed(levels[1:]), strict=True):
            resample = Upsample1d(c_in)
            self.up.append(nn.ModuleList([block(2 * c_out, c_in, i), block(c_in, c_in, i), resample]))
        self.head = nn.Sequential(
            ConvBlock(down_dims[0], down_dims[0], kernel, groups, length(0)),
            SameConv1d(down_dims[0], action_dim, 1),
        )

    def blocks(self) -> list[FiLMResBlock]:
        """The FiLM blocks in the order the forward pass uses them."""
        out = [b for first, second, _ in self.down for b in (first, second)]
        out += list(self.mid)
        return out + [b for first, second, _ in self.up for b in (first, second)]

    def films(self, step: torch.Tensor, global_cond: torch.Tensor) -> list[torch.Tensor]:
        """Each block's FiLM (scale, shift) vector, (B, 2·C) per block."""
        cond = torch.cat([self.step_embedding(step), global_cond], dim=-1)  # (B, step_dim + G)
        return [b.film(cond) for b in self.blocks()]

    def forward(
        self,
        x: torch.Tensor,
        step: torch.Tensor,
        global_cond: torch.Tensor,
    ) -> torch.Tensor:
        """x (B, T, D), step (B,), global_cond (B, G) → (B, T, D)."""
        film = iter(self.films(step, global_cond))
        h = x.transpose(1, 2)  # (B, D, T)
        skips = []
        for first, second, downsample in self.down:
            h = second(first(h, next(film)), next(film))
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, next(film))
        for first, second, upsample in self.up:
            h = torch.cat([contiguous_grad(h), skips.pop()], dim=1)
            h = upsample(second(first(h, next(film)), next(film)))
        return self.head(h).transpose(1, 2)
