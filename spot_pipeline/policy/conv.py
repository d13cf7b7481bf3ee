"""Convolutions over the UNet's short sequences (1 to 4 steps) as matrix products. Inference goes
through `flat.FlatUnet`, which makes the whole network a few products; in training these do it per
layer. Over such sequences oneDNN's convolutions took 1.2–3× longer forward and back than the
products, and the strided and transposed ones 8 ms each back, a sixth of a training step."""

from __future__ import annotations

import torch
from torch import nn


def _product(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, pad: int, stride: int
) -> torch.Tensor:
    """x (B, C_in, T) convolved with weight (C_out, C_in, taps), zero-padded by `pad` on both ends, as
    one product over the windows → (B, C_out, T_out)."""
    B, c_in, T = x.shape
    taps = weight.shape[-1]
    if taps == T == 1 and pad == 0:  # one step, one tap: no windows to cut or fold back
        T_out, windows = 1, x.view(B, c_in)
    else:
        windows = nn.functional.pad(x, (pad, pad)).unfold(2, taps, stride)  # (B, C_in, T_out, taps)
        T_out = windows.shape[2]
        windows = windows.permute(0, 2, 1, 3).reshape(B * T_out, c_in * taps)
    out = torch.addmm(bias, windows, weight.reshape(len(weight), -1).t())  # (B·T_out, C_out)
    return out.view(B, T_out, -1).transpose(1, 2)


class _ContiguousGrad(torch.autograd.Function):
    """The identity, handing its gradient back contiguous: Mish's backward ran 10× slower on the
    strided gradients that a stack or a concatenation hands back."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad.contiguous()


def contiguous_grad(x: torch.Tensor) -> torch.Tensor:
    """x, its gradient made contiguous on the way back."""
    return _ContiguousGrad.apply(x)


def _middle_taps(weight: torch.Tensor, reach: int) -> torch.Tensor:
    """A kernel (C_out, C_in, taps)'s taps within `reach` of its middle (itself where that is all)."""
    half = weight.shape[-1] // 2
    return weight if reach >= half else weight[:, :, half - reach : half + reach + 1]


class SameConv1d(nn.Conv1d):
    """A 'same'-padded odd-kernel convolution over the taps that can touch data (on a sequence
    shorter than its reach the others see only zero padding). Built for sequences of at most `length`,
    it keeps only those taps, drawn as the full kernel's initialisation draws them: the others would
    never train, and their gradients, optimiser state and average cost a tenth of a training step."""

    def __init__(self, c_in: int, c_out: int, kernel: int, length: int | None = None) -> None:
        super().__init__(c_in, c_out, kernel, padding=kernel // 2)
        if length is not None and length - 1 < kernel // 2:
            self.weight = nn.Parameter(_middle_taps(self.weight.detach(), length - 1).clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C_in, T) → (B, C_out, T)
        kept = self.weight.shape[-1] // 2
        reach = min(self.kernel_size[0] // 2, x.shape[-1] - 1)
        if reach > kept:
            raise ValueError(f"a sequence of {x.shape[-1]} is longer than this convolution was built for")
        return _product(x, _middle_taps(self.weight, reach), self.bias, reach, 1)

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args, **kwargs) -> None:
        # A checkpoint of the full kernel (saved before the trimming) loads its middle taps.
        weight = state_dict.get(prefix + "weight")
        if weight is not None and weight.shape[-1] > self.weight.shape[-1]:
            state_dict[prefix + "weight"] = _middle_taps(weight, self.weight.shape[-1] // 2)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class Downsample1d(nn.Conv1d):
    """Halves the length: kernel 3, stride 2, padding 1."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, channels, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T) → (B, C, ⌈T/2⌉)
        return _product(x, self.weight, self.bias, 1, 2)


class Upsample1d(nn.ConvTranspose1d):
    """Doubles the length: transposed kernel 4, stride 2, padding 1."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, channels, 4, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T) → (B, C, 2T)
        # The transposed convolution is the plain one, its kernel flipped and its channels swapped,
        # over the input with a zero between samples, padded by kernel − 1 − padding = 2.
        B, C, T = x.shape
        spread = torch.stack([contiguous_grad(x), torch.zeros_like(x)], dim=-1).reshape(B, C, 2 * T)[..., :-1]
        return _product(spread, self.weight.transpose(0, 1).flip(-1), self.bias, 2, 1)
