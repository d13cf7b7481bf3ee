"""A 'same'-padded convolution for short sequences. Inference goes through `flat.FlatUnet`, which turns
every convolution into one matrix product; in training this one skips the taps that only see padding."""

from __future__ import annotations

import torch
from torch import nn


class SameConv1d(nn.Conv1d):
    """A 'same'-padded odd-kernel convolution that, on a sequence shorter than its reach, uses only the
    taps that can touch data (the others see zero padding): the same result for less work."""

    def __init__(self, c_in: int, c_out: int, kernel: int) -> None:
        super().__init__(c_in, c_out, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C_in, T) → (B, C_out, T)
        half = self.kernel_size[0] // 2
        reach = min(half, x.shape[-1] - 1)
        weight = self.weight[:, :, half - reach : half + reach + 1]
        return nn.functional.conv1d(x, weight, self.bias, padding=reach)
