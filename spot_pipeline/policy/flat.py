"""The UNet for inference, flattened. Over a horizon of a few keyframes every convolution of a (B, C, T)
sequence is a linear map of the flattened (B, C·T) vector, so each is one matrix product, built once
from the layer itself; GroupNorm over contiguous channel groups stays GroupNorm on the flat vector. A
prediction is a chain of small products whose cost is the number of operations, not the arithmetic:
this is about a third as many as the layered network's."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.functional import group_norm, linear, mish

from spot_pipeline.policy.unet import ConditionalUnet1D, FiLMResBlock


def dense(layer: nn.Module, channels: int, length: int, time_major: bool = False) -> tuple[torch.Tensor, ...]:
    """The weight (C_out·T_out, C_in·T_in) and bias (C_out·T_out,) of a convolution layer applied to
    a sequence of `length`, as a map of flattened vectors (channel-major; `time_major` input: (T, C));
    and the output's channels and length."""
    with torch.no_grad():
        basis = torch.eye(channels * length)
        basis = (
            basis.view(-1, length, channels).transpose(1, 2)
            if time_major
            else basis.view(-1, channels, length)
        )
        bias = layer(torch.zeros(1, channels, length))  # (1, C_out, T_out)
        weight = (layer(basis) - bias).reshape(channels * length, -1).T.contiguous()
    return weight, bias.reshape(-1).contiguous(), bias.shape[1], bias.shape[2]


def _repeat(parameter: torch.Tensor, length: int) -> torch.Tensor:
    return parameter.detach().repeat_interleave(length).contiguous()


class FlatGroupNormMish:
    """GroupNorm then Mish on (B, C·T) vectors of one length."""

    def __init__(self, norm: nn.GroupNorm, length: int) -> None:
        self.groups, self.eps = norm.num_groups, norm.eps
        self.weight, self.bias = _repeat(norm.weight, length), _repeat(norm.bias, length)

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        return mish(group_norm(h, self.groups, self.weight, self.bias, self.eps))


class FlatBlock:
    """A FiLM residual block on flat vectors; the first convolution and the skip share one product."""

    def __init__(self, block: FiLMResBlock, channels: int, length: int, time_major: bool = False) -> None:
        weight, bias, self.channels, self.length = dense(block.first[0], channels, length, time_major)
        self.size = self.channels * length
        self.has_skip = not isinstance(block.skip, nn.Identity)
        if self.has_skip:
            skip_weight, skip_bias, _, _ = dense(block.skip, channels, length, time_major)
            weight, bias = torch.cat([weight, skip_weight]), torch.cat([bias, skip_bias])
        self.first_weight, self.first_bias = weight, bias
        self.first_norm = FlatGroupNormMish(block.first[1], length)
        self.second_weight, self.second_bias, _, _ = dense(block.second[0], self.channels, length)
        self.second_norm = FlatGroupNormMish(block.second[1], length)

    def __call__(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, C_in·T), film (B, 2·C·T) as `expand_films` gives it → (B, C·T)."""
        h = linear(x, self.first_weight, self.first_bias)
        h, skip = h.split(self.size, 1) if self.has_skip else (h, x)
        scale, shift = film.split(self.size, 1)
        h = torch.addcmul(shift, self.first_norm(h), scale)
        return self.second_norm(linear(h, self.second_weight, self.second_bias)) + skip


class FlatUnet:
    """ConditionalUnet1D's forward for one horizon, on flat vectors; its weights are copies, so it is
    built again after the network changes."""

    def __init__(self, unet: ConditionalUnet1D, horizon: int, dim: int) -> None:
        self.horizon, self.dim = horizon, dim
        channels, length, time_major = dim, horizon, True  # the input arrives as (B, T, D)
        self.down: list[tuple[FlatBlock, FlatBlock, tuple | None]] = []
        skips = []
        for first, second, resample in unet.down:
            a = FlatBlock(first, channels, length, time_major)
            b = FlatBlock(second, a.channels, length)
            skips.append((b.channels, length))
            channels, time_major = b.channels, False
            step = None
            if not isinstance(resample, nn.Identity):
                weight, bias, channels, length = dense(resample, channels, length)
                step = (weight, bias)
            self.down.append((a, b, step))
        self.mid = [FlatBlock(block, channels, length) for block in unet.mid]
        self.up: list[tuple[FlatBlock, FlatBlock, tuple]] = []
        for first, second, resample in unet.up:
            skip_channels, length = skips.pop()
            a = FlatBlock(first, channels + skip_channels, length)
            b = FlatBlock(second, a.channels, length)
            weight, bias, channels, length = dense(resample, b.channels, length)
            self.up.append((a, b, (weight, bias)))
        head, out = unet.head
        self.head_weight, self.head_bias, channels, _ = dense(head[0], channels, length)
        self.head_norm = FlatGroupNormMish(head[1], length)
        weight, bias, _, _ = dense(out, channels, length)
        time_major_order = torch.arange(dim * length).view(dim, length).T.reshape(-1)  # (T·D,) of (D, T)
        self.out_weight, self.out_bias = weight[time_major_order].contiguous(), bias[time_major_order]

    def blocks(self) -> list[FlatBlock]:
        """The blocks in the order of ConditionalUnet1D.blocks."""
        out = [block for a, b, _ in self.down for block in (a, b)] + self.mid
        return out + [block for a, b, _ in self.up for block in (a, b)]

    def expand_films(self, films: list[torch.Tensor]) -> list[torch.Tensor]:
        """Per-block FiLM vectors (B, 2·C) → (B, 2·C·T): each channel's scale and shift at every step."""
        return [
            f.repeat_interleave(block.length, dim=1) for f, block in zip(films, self.blocks(), strict=True)
        ]

    def __call__(self, x: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        """x (B, T, D) and the expanded FiLM vectors → (B, T, D), as ConditionalUnet1D.forward."""
        film = iter(films)
        h = x.reshape(len(x), -1)  # (B, T·D)
        skips = []
        for a, b, step in self.down:
            h = b(a(h, next(film)), next(film))
            skips.append(h)
            if step is not None:
                h = linear(h, *step)
        for block in self.mid:
            h = block(h, next(film))
        for a, b, step in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = linear(b(a(h, next(film)), next(film)), *step)
        h = self.head_norm(linear(h, self.head_weight, self.head_bias))
        return linear(h, self.out_weight, self.out_bias).view(len(x), self.horizon, self.dim)
