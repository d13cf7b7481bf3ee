"""The UNet for inference, flattened. Over a horizon of a few keyframes every convolution of a (B, C, T)
sequence is a linear map of the flattened (B, C·T) vector, so each is one matrix product, built once
from the layer itself; GroupNorm over contiguous channel groups stays GroupNorm on the flat vector. A
prediction is a chain of small products whose cost is the number of operations, not the arithmetic:
this is about a third as many as the layered network's.

The products of a vector by a matrix go through NumPy's BLAS (OpenBLAS): PyTorch's CPU wheel uses
MKL, whose single-row products ran at a third to a half of OpenBLAS's speed on the AMD CPU of our
benchmarks, and at batch 1 these products are nearly all of a prediction's time."""

from __future__ import annotations

import numpy as np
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


class Dense:
    """A dense map of flat vectors, y = x Wᵀ + b, multiplied by NumPy (for inference only: no gradient)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        self.weight_t = weight.detach().numpy().T.copy()  # (in, out): NumPy's row-major product
        self.bias = bias.detach().numpy().copy()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in) → (B, out)."""
        y = np.matmul(x.numpy(), self.weight_t)
        y += self.bias
        return torch.from_numpy(y)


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
        self.first = Dense(weight, bias)
        self.first_norm = FlatGroupNormMish(block.first[1], length)
        self.second = Dense(*dense(block.second[0], self.channels, length)[:2])
        self.second_norm = FlatGroupNormMish(block.second[1], length)

    def __call__(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, C_in·T), film (B, 2·C·T): each channel's scale and shift at every step → (B, C·T)."""
        h = self.first(x)
        h, skip = h.split(self.size, 1) if self.has_skip else (h, x)
        scale, shift = film.split(self.size, 1)
        h = torch.addcmul(shift, self.first_norm(h), scale)
        return self.second_norm(self.second(h)) + skip


class FlatUnet:
    """ConditionalUnet1D's forward for one horizon, on flat vectors; its weights are copies, so it is
    built again after the network changes."""

    def __init__(self, unet: ConditionalUnet1D, horizon: int, dim: int) -> None:
        self.horizon, self.dim = horizon, dim
        channels, length, time_major = dim, horizon, True  # the input arrives as (B, T, D)
        self.down: list[tuple[FlatBlock, FlatBlock, Dense | None]] = []
        skips = []
        for first, second, resample in unet.down:
            a = FlatBlock(first, channels, length, time_major)
            b = FlatBlock(second, a.channels, length)
            skips.append((b.channels, length))
            channels, time_major = b.channels, False
            step = None
            if not isinstance(resample, nn.Identity):
                weight, bias, channels, length = dense(resample, channels, length)
                step = Dense(weight, bias)
            self.down.append((a, b, step))
        self.mid = [FlatBlock(block, channels, length) for block in unet.mid]
        self.up: list[tuple[FlatBlock, FlatBlock, Dense]] = []
        for first, second, resample in unet.up:
            skip_channels, length = skips.pop()
            a = FlatBlock(first, channels + skip_channels, length)
            b = FlatBlock(second, a.channels, length)
            weight, bias, channels, length = dense(resample, b.channels, length)
            self.up.append((a, b, Dense(weight, bias)))
        head, out = unet.head
        weight, bias, channels, _ = dense(head[0], channels, length)
        self.head, self.head_norm = Dense(weight, bias), FlatGroupNormMish(head[1], length)
        weight, bias, _, _ = dense(out, channels, length)
        time_major_order = torch.arange(dim * length).view(dim, length).T.reshape(-1)  # (T·D,) of (D, T)
        self.out = Dense(weight[time_major_order], bias[time_major_order])

        # Every block's FiLM layer as one product, its rows repeated over each block's length: the
        # FiLM vector is a part from the diffusion step plus a part from the condition (Mish acts per
        # element, the layer is linear), so at inference the step part is the same for every
        # prediction and the condition part the same for every denoising step.
        self.step_embedding = unet.step_embedding
        n = unet.step_embedding.dim
        films = [
            (block.film[1], flat.length) for block, flat in zip(unet.blocks(), self.blocks(), strict=True)
        ]
        with torch.no_grad():
            self.step_film_weight = torch.cat([f.weight[:, :n].repeat_interleave(L, 0) for f, L in films])
            self.cond_film_weight = torch.cat([f.weight[:, n:].repeat_interleave(L, 0) for f, L in films])
            self.cond_film_bias = torch.cat([f.bias.repeat_interleave(L) for f, L in films])
        self.film_sizes = [2 * block.size for block in self.blocks()]

    def blocks(self) -> list[FlatBlock]:
        """The blocks in the order of ConditionalUnet1D.blocks."""
        out = [block for a, b, _ in self.down for block in (a, b)] + self.mid
        return out + [block for a, b, _ in self.up for block in (a, b)]

    def step_films(self, step: torch.Tensor) -> torch.Tensor:
        """(S,) diffusion steps → the step part of every block's FiLM vector, (S, Σ 2·C·T)."""
        return linear(mish(self.step_embedding(step)), self.step_film_weight)

    def cond_films(self, global_cond: torch.Tensor) -> torch.Tensor:
        """(B, G) conditions → the condition part (bias included), (B, Σ 2·C·T)."""
        return linear(mish(global_cond), self.cond_film_weight, self.cond_film_bias)

    def films(self, step: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """(B,) steps and (B, G) conditions → every block's FiLM vector, (B, Σ 2·C·T)."""
        return self.step_films(step) + self.cond_films(global_cond)

    def __call__(self, x: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        """x (B, T, D) and the FiLM vectors (B, Σ 2·C·T) → (B, T, D), as ConditionalUnet1D.forward."""
        film = iter(films.split(self.film_sizes, dim=1))
        h = x.reshape(len(x), -1)  # (B, T·D)
        skips = []
        for a, b, step in self.down:
            h = b(a(h, next(film)), next(film))
            skips.append(h)
            if step is not None:
                h = step(h)
        for block in self.mid:
            h = block(h, next(film))
        for a, b, step in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = step(b(a(h, next(film)), next(film)))
        return self.out(self.head_norm(self.head(h))).view(len(x), self.horizon, self.dim)
