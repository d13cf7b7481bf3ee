"""The UNet for inference, flattened. Over a horizon of a few keyframes every convolution of a (B, C, T)
sequence is a linear map of the flattened (B, C·T) vector, so each is one matrix product, built once
from the layer itself; GroupNorm over contiguous channel groups stays GroupNorm on the flat vector. A
prediction is a chain of small products whose cost is the number of operations, not the arithmetic:
this is about a third as many as the layered network's.

At batch 1 the products are bound by reading the weights (21 MB in float32 for the default sizes, more
than a shared CPU cache holds from one step to the next), so they are made with fewer bytes
(`PRECISIONS`): through FBGEMM, PyTorch's x86 kernels for a dynamically quantised linear layer, with
8-bit weights scaled per output row and each input quantised to 8 bits as it arrives (`int8`, a
quarter of the bytes, about 1% relative error per product), or half-precision weights on float32
inputs (`float16`, 0.02%). Both add the bias in the same call. In `float32` the products go through
NumPy's BLAS (OpenBLAS): PyTorch's CPU wheel uses MKL, whose single-row products ran at a third to a
half of OpenBLAS's speed on the AMD CPU of our benchmarks. The modules are `nn.Module`s so that a
TorchScript trace finds the packed weights."""

from __future__ import annotations

import functools
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.functional import linear, mish

from spot_pipeline.policy.unet import ConditionalUnet1D, FiLMResBlock

PRECISIONS = ("int8", "float16", "float32")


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


@functools.cache
def quantised_kernels() -> bool:
    """Whether this PyTorch has FBGEMM's dynamically quantised linear kernels (x86 builds do)."""
    return "fbgemm" in torch.backends.quantized.supported_engines and hasattr(
        torch.ops.quantized, "linear_dynamic_fp16"
    )


@functools.cache
def seven_bit_inputs() -> bool:
    """Whether 8-bit inputs must keep to 7 bits: FBGEMM's x86 kernels without VNNI sum pairs of
    products in 16 bits, which full-range inputs can overflow."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return True
    return not ("avx512_vnni" in flags or "avx_vnni" in flags)


class Dense(nn.Module):
    """A dense map of flat vectors, y = x Wᵀ + b, for inference only (no gradient), in one of
    `PRECISIONS` (float32 where this PyTorch lacks the quantised kernels)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, precision: str = "float32") -> None:
        super().__init__()
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, not {precision!r}")
        weight, bias = weight.detach().float().contiguous(), bias.detach().float().contiguous()
        self.precision = precision if quantised_kernels() else "float32"
        if self.precision == "float16":
            self.packed = torch.ops.quantized.linear_prepack_fp16(weight, bias)
        elif self.precision == "int8":
            scale = (weight.abs().amax(dim=1).clamp_min(1e-12) / 127).double()  # (out,)
            with warnings.catch_warnings():  # quantised tensors are deprecated; torch is pinned
                warnings.simplefilter("ignore")
                quantised = torch.quantize_per_channel(
                    weight, scale, torch.zeros(len(weight), dtype=torch.long), 0, torch.qint8
                )
            self.packed = torch.ops.quantized.linear_prepack(quantised, bias)
            self.reduce_range = seven_bit_inputs()
        else:
            self.weight_t = weight.numpy().T.copy()  # (in, out): NumPy's row-major product
            self.bias = bias.numpy().copy()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in) → (B, out)."""
        if self.precision == "float16":
            return torch.ops.quantized.linear_dynamic_fp16(x, self.packed)
        if self.precision == "int8":
            return torch.ops.quantized.linear_dynamic(x, self.packed, self.reduce_range)
        y = np.matmul(x.numpy(), self.weight_t)
        y += self.bias
        return torch.from_numpy(y)


def with_dense_layers(module: nn.Module, precision: str, keep: tuple[nn.Module, ...] = ()) -> None:
    """Every nn.Linear under `module` but those under `keep` replaced, in place, by its Dense of
    `precision`."""
    for name, child in module.named_children():
        if isinstance(child, nn.Linear):
            setattr(module, name, Dense(child.weight, child.bias, precision))
        elif not any(child is k for k in keep):
            with_dense_layers(child, precision, keep)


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


def compose(
    weight: torch.Tensor, bias: torch.Tensor, inner: tuple[torch.Tensor, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """A map whose input begins with the output of a linear `inner` (weight, bias) map, applied to that
    map's input instead: (W_a W_i, W_b) and b + W_a b_i, one product where there were two."""
    inner_weight, inner_bias = inner
    n = inner_weight.shape[0]
    with torch.no_grad():
        return (
            torch.cat([weight[:, :n] @ inner_weight, weight[:, n:]], dim=1),
            bias + weight[:, :n] @ inner_bias,
        )


class FlatBlock(nn.Module):
    """A FiLM residual block on flat vectors; the first convolution and the skip share one product.
    `inner`: a linear map (the upsampling before an up block) taken into the first product."""

    def __init__(
        self,
        block: FiLMResBlock,
        channels: int,
        length: int,
        time_major: bool = False,
        precision: str = "float32",
        inner: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        weight, bias, self.channels, self.length = dense(block.first[0], channels, length, time_major)
        self.size = self.channels * length
        self.has_skip = not isinstance(block.skip, nn.Identity)
        if self.has_skip:
            skip_weight, skip_bias, _, _ = dense(block.skip, channels, length, time_major)
            weight, bias = torch.cat([weight, skip_weight]), torch.cat([bias, skip_bias])
            self.split = [self.size, len(skip_weight)]
        if inner is not None:
            if not self.has_skip:  # the identity skip must see the map's output too: a product of its own
                weight = torch.cat([weight, torch.eye(weight.shape[1])])
                bias = torch.cat([bias, torch.zeros(weight.shape[1])])
                self.has_skip, self.split = True, [self.size, weight.shape[1]]
            weight, bias = compose(weight, bias, inner)
        self.first = Dense(weight, bias, precision)
        self.first_norm = FlatGroupNormMish(block.first[1], length)
        self.second = Dense(*dense(block.second[0], self.channels, length)[:2], precision)
        self.second_norm = FlatGroupNormMish(block.second[1], length)

    def forward(self, x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """x (B, C_in·T); the FiLM scale and shift (B, C·T) of every channel at every step → (B, C·T)."""
        h = self.first(x)
        h, skip = h.split(self.split, dim=1) if self.has_skip else (h, x)
        h = torch.addcmul(shift, self.first_norm(h), scale)
        return self.second_norm(self.second(h)) + skip


class FlatUnet(nn.Module):
    """ConditionalUnet1D's forward for one horizon, on flat vectors; its weights are copies, so it is
    built again after the network changes. `precision`: the products' (`PRECISIONS`)."""

    def __init__(self, unet: ConditionalUnet1D, horizon: int, dim: int, precision: str = "float32") -> None:
        super().__init__()
        self.horizon, self.dim = horizon, dim
        channels, length, time_major = dim, horizon, True  # the input arrives as (B, T, D)
        self.down = nn.ModuleList()  # (block, block, downsampling) per level
        skips = []
        for first, second, resample in unet.down:
            a = FlatBlock(first, channels, length, time_major, precision)
            b = FlatBlock(second, a.channels, length, precision=precision)
            skips.append((b.channels, length))
            channels, time_major = b.channels, False
            step = nn.Identity()
            if not isinstance(resample, nn.Identity):
                weight, bias, channels, length = dense(resample, channels, length)
                step = Dense(weight, bias, precision)
            self.down.append(nn.ModuleList([a, b, step]))
        self.mid = nn.ModuleList(
            [FlatBlock(block, channels, length, precision=precision) for block in unet.mid]
        )
        # Each upsampling is a linear map straight into the next product (the following up block's
        # first product, or the head's), so it is taken into that product's weights: one product fewer
        # per level, and fewer bytes.
        self.up = nn.ModuleList()  # (block, block) per level
        upsample = None
        for first, second, resample in unet.up:
            skip_channels, length = skips.pop()
            a = FlatBlock(first, channels + skip_channels, length, precision=precision, inner=upsample)
            b = FlatBlock(second, a.channels, length, precision=precision)
            weight, bias, channels, length = dense(resample, b.channels, length)
            upsample = (weight, bias)
            self.up.append(nn.ModuleList([a, b]))
        head, out = unet.head
        weight, bias, channels, _ = dense(head[0], channels, length)
        if upsample is not None:
            weight, bias = compose(weight, bias, upsample)
        self.head, self.head_norm = Dense(weight, bias, precision), FlatGroupNormMish(head[1], length)
        weight, bias, _, _ = dense(out, channels, length)
        time_major_order = torch.arange(dim * length).view(dim, length).T.reshape(-1)  # (T·D,) of (D, T)
        self.out = Dense(weight[time_major_order], bias[time_major_order], precision)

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
                precision,
            )
        # every block's scale, then its shift: the FiLM vector in one split per step
        self.film_sizes = [block.size for block in self.blocks() for _ in range(2)]

    def blocks(self) -> list[FlatBlock]:
        """The blocks in the order of ConditionalUnet1D.blocks."""
        out = [block for a, b, _ in self.down for block in (a, b)] + list(self.mid)
        return out + [block for a, b in self.up for block in (a, b)]

    def step_films(self, step: torch.Tensor) -> torch.Tensor:
        """(S,) diffusion steps → the step part of every block's FiLM vector, (S, Σ 2·C·T)."""
        return linear(mish(self.step_embedding(step)), self.step_film_weight)

    def cond_films(self, global_cond: torch.Tensor) -> torch.Tensor:
        """(B, G) conditions → the condition part (bias included), (B, Σ 2·C·T)."""
        return self.cond_film(mish(global_cond).contiguous())

    def films(self, step: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """(B,) steps and (B, G) conditions → every block's FiLM vector, (B, Σ 2·C·T)."""
        return self.step_films(step) + self.cond_films(global_cond)

    def forward(self, x: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        """x (B, T, D) and the FiLM vectors (B, Σ 2·C·T) → (B, T, D), as ConditionalUnet1D.forward."""
        film = iter(films.split(self.film_sizes, dim=1))  # scale, shift, scale, ... (B, C·T) each
        h = x.reshape(len(x), -1)  # (B, T·D)
        skips = []
        for a, b, step in self.down:
            h = b(a(h, next(film), next(film)), next(film), next(film))
            skips.append(h)
            h = step(h)
        for block in self.mid:
            h = block(h, next(film), next(film))
        for a, b in self.up:
            h = torch.cat([h, skips.pop()], dim=1)  # h not yet upsampled: a's product does it
            h = b(a(h, next(film), next(film)), next(film), next(film))
        return self.out(self.head_norm(self.head(h))).view(len(x), self.horizon, self.dim)
