"""The policy's networks: an observation encoder, the denoising UNet and the end-state classifier."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import nn

from spot_pipeline.policy.unet import ConditionalUnet1D

POSE_DIM = 9  # normalised translation (3) + 6D rotation (6)
LANGUAGE_DIM = 384  # all-MiniLM-L6-v2


@dataclass
class NetworkConfig:
    """Sizes of the networks (defaults as in SPOT and diffusion_policy)."""

    horizon: int = 4  # future keyframes predicted
    n_obs: int = 2  # poses observed: the previous keyframe(s) and the current pose
    # ... and where the episode started, for a task whose demos end where they began (a kettle put
    # back where it stood, which the last two poses no longer show): the start's position alone (its
    # turn says nothing of where the task ends), for other tasks nothing (`data.seen_start`); and only
    # in a network trained on such a task (`train` turns it off otherwise).
    observe_start: bool = True
    # A symmetric target's samples are turned so that the episode's start lies on +x, a direction that
    # stays put along the episode. Facing the current pose instead is undefined as it nears the axis,
    # where a mug is set down: there the turn swings with the noise and the last approach is learnt
    # from inconsistent examples.
    face_start: bool = True
    # The end-state classifier sees the earlier keyframes only for a task that ends where it began (it
    # needs the way there to tell the kettle put back from the kettle not yet lifted); elsewhere the
    # current pose alone, as whether a mug is on its coaster does not depend on the way it came. Seeing
    # them, it keyed on the last step's length, which is the keyframer's spacing: a held-out mug on its
    # coaster, reached by a 35 mm step where the train demos took 15-25 mm, scored 0.75.
    classifier_history: bool = False
    down_dims: tuple[int, ...] = (128, 256, 384)
    kernel: int = 5
    step_embed_dim: int = 128
    obs_hidden: int = 256
    obs_dim: int = 64
    language_proj_dim: int = 64
    max_stages: int = 4
    classifier_hidden: int = 256

    @property
    def observed(self) -> int:
        """Poses the networks see: the start (when observed), the earlier keyframes, the current pose."""
        return self.n_obs + int(self.observe_start)

    def __post_init__(self) -> None:
        self.down_dims = tuple(self.down_dims)
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(f"horizon {self.horizon} must be a multiple of {factor} for this UNet")


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear → LayerNorm → Mish for each pair of sizes."""
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.Mish()]
    return nn.Sequential(*layers)


class PolicyNetwork(nn.Module):
    """Everything with weights: the conditioning, the UNet and the end-state classifier."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = c = config
        obs_in = c.observed * POSE_DIM
        self.obs_encoder = nn.Sequential(
            mlp([obs_in, c.obs_hidden, c.obs_hidden, c.obs_hidden]), nn.Linear(c.obs_hidden, c.obs_dim)
        )
        self.language_proj = nn.Linear(LANGUAGE_DIM, c.language_proj_dim)
        cond_dim = c.obs_dim + c.language_proj_dim + c.max_stages
        self.unet = ConditionalUnet1D(
            POSE_DIM, cond_dim, c.down_dims, c.kernel, c.step_embed_dim, horizon=c.horizon
        )
        self.classifier = nn.Sequential(
            mlp([obs_in + LANGUAGE_DIM + c.max_stages, c.classifier_hidden, c.classifier_hidden]),
            nn.Linear(c.classifier_hidden, 1),
        )

    def condition(self, obs: torch.Tensor, language: torch.Tensor, stage: torch.Tensor) -> torch.Tensor:
        """obs (B, observed, 9), language (B, 384), stage (B,) → (B, G)."""
        return torch.cat(
            [self.obs_encoder(obs.flatten(1)), self.language_proj(language), self.stage_one_hot(stage)],
            dim=-1,
        )

    def stage_one_hot(self, stage: torch.Tensor) -> torch.Tensor:
        """(B,) stage indices → (B, max_stages); stages past the last share its slot."""
        return nn.functional.one_hot(
            stage.clamp(0, self.config.max_stages - 1), self.config.max_stages
        ).float()

    def denoise(self, x: torch.Tensor, step: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, H, 9) noisy future, step (B,), cond (B, G) → (B, H, 9)."""
        return self.unet(x, step, cond)

    def end_logit(self, obs: torch.Tensor, language: torch.Tensor, stage: torch.Tensor) -> torch.Tensor:
        """(B,) logit that the task is done at the current (last observed) pose."""
        features = torch.cat([obs.flatten(1), language, self.stage_one_hot(stage)], dim=-1)
        return self.classifier(features)[:, 0]
