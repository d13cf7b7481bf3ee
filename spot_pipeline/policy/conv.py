"""1D convolutions for short sequences on the CPU. At inference each is one matrix product over
unfolded columns, with its weights kept in that layout: for (B, 384, ≤ 4) inputs PyTorch's conv1d
goes through a slow 2D path that costs more than the arithmetic. In training they are PyTorch's."""

from __future__ import annotations

import torch
from torch import nn


def _inference(module: nn.Module) -> bool:
    return not module.training and not torch.is_grad_enabled()


class _WeightCache:
    """Weights rearranged once per version of the parameter (an optimiser step, a load, a move)."""

    def __init__(self) -> None:
        self._entries: dict = {}

    def get(self, weight: torch.Tensor, key, make) -> torch.Tensor:
        # An in-place update bumps the version; `.to()` or `.data =` swaps the storage instead.
        version = (weight._version, weight.data_ptr(), weight.dtype)
        entry = self._entries.get(key)
        if entry is None or entry[0] != version:
            entry = (version, make())
            self._entries[key] = entry
        return entry[1]


def _columns(x: torch.Tensor, kernel: int, stride: int, padding: int) -> torch.Tensor:
    """(B, C, T) → (B, T_out, C·kernel): the receptive field of every output position."""
    B = x.shape[0]
    cols = nn.functional.pad(x, (padding, padding)).unfold(2, kernel, stride)  # (B, C, T_out, k)
    return cols.permute(0, 2, 1, 3).reshape(B, cols.shape[2], -1)


class Conv1d(nn.Conv1d):
    """nn.Conv1d whose inference is a matrix product."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C_in, T) → (B, C_out, T_out)
        if not _inference(self):
            return super().forward(x)
        cache = self.__dict__.setdefault("_cache", _WeightCache())
        weight = cache.get(
            self.weight, "flat", lambda: self.weight.reshape(self.out_channels, -1).contiguous()
        )
        cols = _columns(x, self.kernel_size[0], self.stride[0], self.padding[0])
        return nn.functional.linear(cols, weight, self.bias).transpose(1, 2)


class SameConv1d(Conv1d):
    """A 'same'-padded odd-kernel convolution that, on a sequence shorter than its reach, uses only the
    taps that can touch data (the others see zero padding): the same result for less work."""

    def __init__(self, c_in: int, c_out: int, kernel: int) -> None:
        super().__init__(c_in, c_out, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C_in, T) → (B, C_out, T)
        half = self.kernel_size[0] // 2
        reach = min(half, x.shape[-1] - 1)
        if not _inference(self):
            weight = self.weight[:, :, half - reach : half + reach + 1]
            return nn.functional.conv1d(x, weight, self.bias, padding=reach)
        cache = self.__dict__.setdefault("_cache", _WeightCache())
        weight = cache.get(
            self.weight,
            reach,
            lambda: (
                self.weight[:, :, half - reach : half + reach + 1].reshape(self.out_channels, -1).contiguous()
            ),
        )
        cols = _columns(x, 2 * reach + 1, 1, reach)  # (B, T, C·k)
        return nn.functional.linear(cols, weight, self.bias).transpose(1, 2)


class ConvTranspose1d(nn.ConvTranspose1d):
    """nn.ConvTranspose1d whose inference is a matrix product and an overlap-add."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C_in, T) → (B, C_out, T_out)
        if not _inference(self):
            return super().forward(x)
        k, s, p = self.kernel_size[0], self.stride[0], self.padding[0]
        cache = self.__dict__.setdefault("_cache", _WeightCache())
        weight = cache.get(
            self.weight, "flat", lambda: self.weight.reshape(self.in_channels, -1).T.contiguous()
        )
        B, _, T = x.shape
        rows = x.transpose(1, 2).reshape(B * T, -1)  # 2-D: one matrix product, not a batch of them
        parts = nn.functional.linear(rows, weight).view(B, T, self.out_channels, k)
        full = x.new_zeros(B, self.out_channels, (T - 1) * s + k)
        for tap in range(k):  # input position i lands on output position i·s + tap
            full[:, :, tap : tap + (T - 1) * s + 1 : s] += parts[..., tap].transpose(1, 2)
        out = full[:, :, p : full.shape[-1] - p]
        return out + self.bias[None, :, None] if self.bias is not None else out
