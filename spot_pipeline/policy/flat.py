"""The UNet for inference, flattened. Over a horizon of a few keyframes every convolution of a (B, C, T)
sequence is a linear map of the flattened (B, C·T) vector, so each is one matrix product, built once
from the layer itself; GroupNorm over contiguous channel groups stays GroupNorm on the flat vector. A
prediction is a chain of small products whose cost is the number of operations, not the arithmetic:
this is about a third as many as the layered network's.

At batch 1 the products are bound by reading the weights (21 MB in float32 for the default sizes, more
than a shared CPU cache holds from one step to the next), so by default they are made with 8-bit weights,
one scale per output row (`int8`): a quarter of the bytes, which stay in cache, for about 1% relative
error in the network's output. The float32 products go through NumPy's BLAS (OpenBLAS): PyTorch's CPU
wheel uses MKL, whose single-row products ran at a third to a half of OpenBLAS's speed on the AMD CPU of
our benchmarks."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn.functional import linear, mish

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


# PyTorch's CPU kernel for 8-bit weights and bfloat16 inputs; it takes inner sizes in multiples of 32.
_INT8_PRODUCT = getattr(torch.ops.aten, "_weight_int8pack_mm", None)
_INT8_MULTIPLE = 32


class Dense:
    """A dense map of flat vectors, y = x Wᵀ + b, for inference only (no gradient): with `int8`, by
    8-bit weights scaled per output row, otherwise by NumPy in float32."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, int8: bool = False) -> None:
        weight = weight.detach().float()
        self.int8 = int8 and _INT8_PRODUCT is not None
        if self.int8:
            self.pad = -weight.shape[1] % _INT8_MULTIPLE  # zero columns up to the kernel's multiple
            weight = torch.nn.functional.pad(weight, (0, self.pad))
            scale = weight.abs().amax(dim=1).clamp_min(1e-12) / 127  # (out,)
            self.weight_int8 = (weight / scale[:, None]).round().clamp(-127, 127).to(torch.int8)  # (out, in)
            self.scale = scale.bfloat16()
            self.bias_t = bias.detach().float().clone()
        else:
            self.weight_t = weight.numpy().T.copy()  # (in, out): NumPy's row-major product
            self.bias = bias.detach().numpy().copy()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in) → (B, out)."""
        if self.int8:
            x = torch.nn.functional.pad(x, (0, self.pad)) if self.pad else x
            # bfloat16 + float32 bias: promoted to float32 in the one addition
            return torch.add(_INT8_PRODUCT(x.bfloat16(), self.weight_int8, self.scale), self.bias_t)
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
        # torch.group_norm itself: functional.group_norm's checks cost as much as the norm at this size
        return mish(torch.group_norm(h, self.groups, self.weight, self.bias, self.eps, False))


class FlatBlock:
    """A FiLM residual block on flat vectors; the first convolution and the skip share one product."""

    def __init__(
        self, block: FiLMResBlock, channels: int, length: int, time_major: bool = False, int8: bool = False
    ) -> None:
        weight, bias, self.channels, self.length = dense(block.first[0], channels, length, time_major)
        self.size = self.channels * length
        self.has_skip = not isinstance(block.skip, nn.Identity)
        if self.has_skip:
            skip_weight, skip_bias, _, _ = dense(block.skip, channels, length, time_major)
            weight, bias = torch.cat([weight, skip_weight]), torch.cat([bias, skip_bias])
        self.first = Dense(weight, bias, int8)
        self.first_norm = FlatGroupNormMish(block.first[1], length)
        self.second = Dense(*dense(block.second[0], self.channels, length)[:2], int8)
        self.second_norm = FlatGroupNormMish(block.second[1], length)

    def __call__(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, C_in·T), film (B, 2·C·T): each channel's scale and shift at every step → (B, C·T)."""
        h = self.first(x)
        n = self.size
        h, skip = (h[:, :n], h[:, n:]) if self.has_skip else (h, x)
        scale, shift = film[:, :n], film[:, n:]
        h = torch.addcmul(shift, self.first_norm(h), scale)
        return self.second_norm(self.second(h)) + skip


class FlatUnet:
    """ConditionalUnet1D's forward for one horizon, on flat vectors; its weights are copies, so it is
    built again after the network changes. `int8`: the products with 8-bit weights."""

    def __init__(self, unet: ConditionalUnet1D, horizon: int, dim: int, int8: bool = False) -> None:
        self.horizon, self.dim = horizon, dim
        channels, length, time_major = dim, horizon, True  # the input arrives as (B, T, D)
        self.down: list[tuple[FlatBlock, FlatBlock, Dense | None]] = []
        skips = []
        for first, second, resample in unet.down:
            a = FlatBlock(first, channels, length, time_major, int8)
            b = FlatBlock(second, a.channels, length, int8=int8)
            skips.append((b.channels, length))
            channels, time_major = b.channels, False
            step = None
            if not isinstance(resample, nn.Identity):
                weight, bias, channels, length = dense(resample, channels, length)
                step = Dense(weight, bias, int8)
            self.down.append((a, b, step))
        self.mid = [FlatBlock(block, channels, length, int8=int8) for block in unet.mid]
        self.up: list[tuple[FlatBlock, FlatBlock, Dense]] = []
        for first, second, resample in unet.up:
            skip_channels, length = skips.pop()
            a = FlatBlock(first, channels + skip_channels, length, int8=int8)
            b = FlatBlock(second, a.channels, length, int8=int8)
            weight, bias, channels, length = dense(resample, b.channels, length)
            self.up.append((a, b, Dense(weight, bias, int8)))
        head, out = unet.head
        weight, bias, channels, _ = dense(head[0], channels, length)
        self.head, self.head_norm = Dense(weight, bias, int8), FlatGroupNormMish(head[1], length)
        weight, bias, _, _ = dense(out, channels, length)
        time_major_order = torch.arange(dim * length).view(dim, length).T.reshape(-1)  # (T·D,) of (D, T)
        self.out = Dense(weight[time_major_order], bias[time_major_order], int8)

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
            self.cond_film = Dense(
                torch.cat([f.weight[:, n:].repeat_interleave(L, 0) for f, L in films]),
                torch.cat([f.bias.repeat_interleave(L) for f, L in films]),
                int8,
            )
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
        return self.cond_film(mish(global_cond).contiguous())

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
