"""DDIM on a squared-cosine noise schedule: training noise, and deterministic few-step sampling."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

PREDICTIONS = ("epsilon", "sample")


def squared_cosine_alpha_bars(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """ᾱ_t for t = 0…steps−1 of the squared-cosine schedule (Nichol & Dhariwal), betas capped."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), max_beta) for i in range(steps)]
    return torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float64), dim=0)


@dataclass
class DDIM:
    """The noise schedule and the sampler; `prediction` says what the network outputs."""

    train_steps: int = 100
    inference_steps: int = 10
    prediction: str = "epsilon"  # epsilon | sample
    clip: float = 1.0  # predicted clean samples are clipped to [-clip, clip]

    def __post_init__(self) -> None:
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, not {self.prediction!r}")
        self.alpha_bars = squared_cosine_alpha_bars(self.train_steps).float()  # (train_steps,)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """x_t from clean x0 (B, T, D), noise like it, and steps (B,)."""
        a = self.alpha_bars[step][:, None, None]
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def target(self, x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """What the network is trained to output."""
        return noise if self.prediction == "epsilon" else x0

    def timesteps(self) -> list[int]:
        """The inference steps, from the noisiest down to 0."""
        stride = self.train_steps // self.inference_steps
        return list(range(0, self.train_steps, stride))[::-1]

    def sample(
        self, denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor
    ) -> torch.Tensor:
        """Deterministic DDIM (η = 0) from pure noise (B, T, D); denoise(x_t, steps) is the network."""
        x = noise
        steps = self.timesteps()
        # The schedule's numbers as Python floats: a few-step sample is a chain of small operations, and
        # each on a 0-d tensor costs as much as one on the sample.
        bars = [float(self.alpha_bars[t]) for t in steps] + [1.0]
        for i, t in enumerate(steps):
            a_t, a_prev = bars[i], bars[i + 1]
            out = denoise(x, torch.full((x.shape[0],), t, dtype=torch.long))
            if self.prediction == "epsilon":
                x0 = torch.add(x, out, alpha=-math.sqrt(1 - a_t)).mul_(1 / math.sqrt(a_t))
            else:
                x0 = out
            x0 = x0.clamp(-self.clip, self.clip)
            # x_prev = √ᾱ_prev·x0 + √(1−ᾱ_prev)·ε, with ε = (x − √ᾱ_t·x0)/√(1−ᾱ_t) consistent with the
            # clipped x0: a sum of x0 and x
            keep = math.sqrt(1 - a_prev) / math.sqrt(1 - a_t)  # 0 at the last step: x0 itself
            x = (x0 * (math.sqrt(a_prev) - keep * math.sqrt(a_t))).add_(x, alpha=keep) if keep else x0
        return x
