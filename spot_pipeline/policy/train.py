"""Training: DDIM noise-prediction loss on keyframe futures plus BCE on the end state, AdamW with a
warmed-up cosine schedule, an EMA of the weights, pose-noise and symmetry augmentation."""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field

import torch
from scipy.spatial.transform import Rotation
from torch import nn

from spot_pipeline import progress
from spot_pipeline.policy import language
from spot_pipeline.policy.data import (
    Demo,
    Normaliser,
    Samples,
    Symmetry,
    ends_where_it_began,
    facing_turn,
    facing_turns,
    make_samples,
    network_views,
    rotation_z,
)
from spot_pipeline.policy.diffusion import DDIM
from spot_pipeline.policy.network import NetworkConfig, PolicyNetwork
from spot_pipeline.policy.policy import Policy, PolicyConfig


@dataclass
class TrainConfig:
    """Optimisation and augmentation settings (SPOT / diffusion_policy defaults)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    prediction: str = "sample"  # sample | epsilon (sample converges far sooner on these few dimensions)
    train_steps: int = 100
    inference_steps: int = 10
    execute: int = 1
    steps: int = 2000  # gradient steps; `epochs` overrides
    epochs: int | None = None
    batch_size: int = 128
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_power: float = 0.75
    noise_deg: float = 5.0  # observed poses are perturbed by up to this turn …
    # … and this shift; the targets stay the demo's keyframes. 5 mm, not 1: in closed loop the observed
    # pose is off by a few millimetres (tracking, and the object settling in the fingers), and a policy
    # that has never seen that mistakes a kettle being lifted for one being put back.
    noise_m: float = 0.005
    # This fraction of the samples sees one observed pose (not the start) as an in-hand slip leaves it:
    # turned by up to slip_deg about a random axis through a point of the object up to slip_pivot_m from
    # its origin (where the fingers hold it), the targets still the demo's. A policy that had never seen
    # a tilted kettle near its start took one for a kettle put back after the pour, and put it down.
    slip_fraction: float = 0.25
    slip_deg: float = 20.0
    slip_pivot_m: float = 0.12
    end_pos_weight: float | None = None  # BCE weight of end-state positives; None: balance the classes
    # The end-state classifier learns from a handful of positives a demo (its last few frames), and at
    # the UNet's 1e-4 its held-out end poses stayed at 0.88-0.94, under the 0.95 that fires; its own
    # rate (it shares no weights with the rest) lets it reach that within the same steps.
    end_lr: float = 1e-3
    # The classifier's observed poses are moved by up to this much more: the demos' end poses spread over
    # a few millimetres (tracking, and where each was put down), and a classifier that drew its edge
    # tighter called a held-out mug set on its coaster 0.945 done, under the 0.95 that fires. Drawn from
    # a generator of its own, so the diffusion's samples are the same with or without it.
    end_noise_m: float = 0.005
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.network, dict):
            self.network = NetworkConfig(**self.network)
        self.betas = tuple(self.betas)


class EMA:
    """Exponential moving average of weights with the warm-up decay 1 − (1 + step)^−power."""

    def __init__(self, model: nn.Module, power: float, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0
        self._shadow = list(self.model.parameters())

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Blend the live weights in."""
        self.step += 1
        decay = min(max(1 - (1 + self.step) ** -self.power, 0.0), self.max_decay)
        torch._foreach_lerp_(self._shadow, [p.detach() for p in model.parameters()], 1 - decay)


def _small_turns(n: int, max_rad: float, generator: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) turns about random axes by angles uniform in [0, max_rad]."""
    axis = nn.functional.normalize(torch.randn(n, 3, generator=generator, dtype=torch.float64), dim=-1)
    angle = torch.rand(n, 1, generator=generator, dtype=torch.float64) * max_rad
    return torch.from_numpy(Rotation.from_rotvec((axis * angle).numpy()).as_matrix())


def _slip(obs: torch.Tensor, config: TrainConfig, generator: torch.Generator, first: int) -> torch.Tensor:
    """obs (B, n, 4, 4) with one pose from index `first` on, in `slip_fraction` of the samples, turned
    about a random point of the object as an in-hand slip turns it."""
    B, n = obs.shape[:2]
    slipped = torch.rand(B, generator=generator, dtype=torch.float64) < config.slip_fraction
    which = torch.randint(first, n, (B,), generator=generator)
    turn = _small_turns(B, math.radians(config.slip_deg), generator)  # (B, 3, 3)
    pivot = nn.functional.normalize(torch.randn(B, 3, generator=generator, dtype=torch.float64), dim=-1)
    pivot = pivot * torch.rand(B, 1, generator=generator, dtype=torch.float64) * config.slip_pivot_m
    X_pivot = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)  # X · T(p) · R · T(−p): turned about p
    X_pivot[:, :3, :3] = turn
    X_pivot[:, :3, 3] = pivot - (turn @ pivot[..., None])[..., 0]
    rows = torch.arange(B)[slipped]
    out = obs.clone()
    out[rows, which[slipped]] = obs[rows, which[slipped]] @ X_pivot[slipped]
    return out


def augment(
    obs: torch.Tensor,
    future: torch.Tensor,
    start: torch.Tensor,
    target_faced: torch.Tensor,
    source_z: torch.Tensor,
    config: TrainConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """obs (B, n, 4, 4), future (B, H, 4, 4), start (B, 4, 4): a random turn of a symmetric source about
    its own axis applied to the whole sample, noise (and now and then a slip) on the observed poses
    only, then a symmetric target's sample turned to face the episode's start (or the current pose), as
    at inference.
    Also the noisy obs, never slipped, turned to face the current pose: what the end-state classifier
    sees (slips labelled as the poses they left made it call a pot 2 cm above its end placed)."""
    B = len(obs)
    turn_s = rotation_z(torch.rand(B, generator=generator, dtype=torch.float64) * 2 * math.pi)
    eye = torch.eye(4, dtype=torch.float64).expand(B, 4, 4)
    right = torch.where(source_z[:, None, None], turn_s, eye)[:, None]  # (B, 1, 4, 4)
    obs, future = obs @ right, future @ right
    turns = _small_turns(B * obs.shape[1], math.radians(config.noise_deg), generator).view(B, -1, 3, 3)
    noisy = shifted(obs, config.noise_m, generator)
    noisy[..., :3, :3] = obs[..., :3, :3] @ turns
    slipped = noisy
    if config.slip_fraction > 0:
        slipped = _slip(noisy, config, generator, first=int(config.network.observe_start))
    faced = start if config.network.face_start else slipped[:, -1]
    left = facing_turn(faced, target_faced)[:, None]  # (B, 1, 4, 4)
    left_now = facing_turn(noisy[:, -1], target_faced)[:, None]
    return left @ slipped, left @ future, left_now @ noisy


def shifted(X: torch.Tensor, radius_m: float, generator: torch.Generator) -> torch.Tensor:
    """Poses (B, n, 4, 4) moved each in a random direction by up to radius_m."""
    B, n = X.shape[:2]
    direction = nn.functional.normalize(torch.randn(B, n, 3, generator=generator, dtype=X.dtype), dim=-1)
    out = X.clone()
    out[..., :3, 3] += direction * torch.rand(B, n, 1, generator=generator, dtype=X.dtype) * radius_m
    return out


def fit_normaliser(samples: Samples, target_faced: torch.Tensor, face_start: bool) -> Normaliser:
    """The translation range of the samples' poses as the network sees them (symmetric targets' samples
    turned to face the episode's start or the current pose)."""
    obs, future = torch.from_numpy(samples.obs), torch.from_numpy(samples.future)
    start = torch.from_numpy(samples.start)
    left, left_now = (X[:, None] for X in facing_turns(start, obs[:, -1], target_faced, face_start))
    positions = torch.cat(
        [(X @ Y)[..., :3, 3].reshape(-1, 3) for X, Y in ((left, obs), (left, future), (left_now, obs))]
    )
    return Normaliser.fit(positions.numpy())


def train(
    demos: list[Demo],
    config: TrainConfig,
    symmetries: dict[str, Symmetry] | None = None,
    on_step=None,
    meta: dict | None = None,
) -> tuple[Policy, dict[str, list[float]]]:
    """Train a policy on demos (any mix of tasks); returns it (EMA weights) and the loss history."""
    symmetries = symmetries or {}
    tasks = {d.task: d.description for d in demos}
    names = list(tasks)
    embeddings = language.embed([tasks[n] for n in names])  # (n_tasks, 384)
    returns = {n: ends_where_it_began([d for d in demos if d.task == n]) for n in names}
    # The start is observed only where a task needs it: a network that never uses it is better off
    # without it (on the plant, with its slot held constant, one held-out start of 4 failed in both
    # seeds tried, and none without it).
    net = dataclasses.replace(
        config.network, observe_start=config.network.observe_start and any(returns.values())
    )
    config = dataclasses.replace(config, network=net)
    samples = make_samples(demos, names, net.horizon, net.n_obs, net.observe_start, returns)
    target_faced = torch.tensor([symmetries.get(n, Symmetry()).faced for n in names])[samples.task]
    source_z = torch.tensor([symmetries.get(n, Symmetry()).source_z for n in names])[samples.task]
    normaliser = fit_normaliser(samples, target_faced, net.face_start)

    deterministic = torch.are_deterministic_algorithms_enabled()
    fill = torch.utils.deterministic.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True)
    # Deterministic mode also fills every new tensor with NaN, to catch reads of unset memory: a tenth
    # of a training step, and nothing here reads memory it has not written.
    torch.utils.deterministic.fill_uninitialized_memory = False
    try:
        torch.manual_seed(config.seed)
        generator = torch.Generator().manual_seed(config.seed)
        network = PolicyNetwork(config.network)
        sample_returns = torch.tensor([returns[n] for n in names])[samples.task]  # (N,) bool
        history = _optimise(
            network,
            samples,
            embeddings,
            normaliser,
            (target_faced, source_z, sample_returns),
            config,
            generator,
            on_step,
        )
    finally:
        torch.use_deterministic_algorithms(deterministic)
        torch.utils.deterministic.fill_uninitialized_memory = fill
    policy_config = PolicyConfig(
        config.network, config.train_steps, config.inference_steps, config.prediction, config.execute
    )
    policy = Policy(
        history.pop("_ema"),
        policy_config,
        normaliser,
        tasks,
        embeddings,
        meta,
        {n: symmetries.get(n, Symmetry()) for n in names},
        returns,
    )
    return policy, history


def _optimise(network, samples: Samples, embeddings, normaliser, per_sample, config, generator, on_step):
    ddim = DDIM(config.train_steps, config.inference_steps, config.prediction)
    obs_all = torch.from_numpy(samples.obs)  # (N, observed, 4, 4)
    future_all = torch.from_numpy(samples.future)  # (N, H, 4, 4)
    start_all = torch.from_numpy(samples.start)  # (N, 4, 4)
    end_all = torch.from_numpy(samples.end)
    stage_all = torch.from_numpy(samples.stage)
    task_all = torch.from_numpy(samples.task)
    lang_all = torch.from_numpy(embeddings)[task_all]  # (N, 384)
    # (N,) bool each: the sample's target is faced, its source symmetric, its task ends where it began
    target_faced, source_z, returns = per_sample
    end_weight_all = torch.from_numpy(samples.end_weight)
    positives = float((end_all * end_weight_all).sum())
    pos_weight = config.end_pos_weight
    if pos_weight is None:
        pos_weight = (float(end_weight_all.sum()) - positives) / max(positives, 1.0)
    pos_weight = torch.tensor(float(pos_weight))

    def bce(logit: torch.Tensor, label: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        loss = nn.functional.binary_cross_entropy_with_logits(
            logit, label, weight, pos_weight=pos_weight, reduction="sum"
        )
        return loss / weight.sum().clamp(min=1.0)

    per_epoch = math.ceil(len(samples) / config.batch_size)
    steps = config.epochs * per_epoch if config.epochs else config.steps
    classifier = list(network.classifier.parameters())
    rest = [p for n, p in network.named_parameters() if not n.startswith("classifier.")]
    optimiser = torch.optim.AdamW(
        [{"params": rest}, {"params": classifier, "lr": config.end_lr}],
        lr=config.lr,
        betas=config.betas,
        weight_decay=config.weight_decay,
        fused=True,
    )

    def schedule(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        return 0.5 * (
            1 + math.cos(math.pi * (step - config.warmup_steps) / max(steps - config.warmup_steps, 1))
        )

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, schedule)
    ema = EMA(network, config.ema_power)
    history: dict[str, list] = {"step": [], "loss": [], "diffusion_loss": [], "end_loss": [], "lr": []}
    started = time.perf_counter()
    network.train()
    order = torch.randperm(len(samples), generator=generator)
    end_generator = torch.Generator().manual_seed(config.seed + 1)
    cursor = 0
    for step in progress.track(range(steps), total=steps, unit="steps", description="train"):
        if cursor + config.batch_size > len(order):
            order, cursor = torch.randperm(len(samples), generator=generator), 0
        idx = order[cursor : cursor + config.batch_size]
        cursor += config.batch_size
        obs, future, obs_now = augment(
            obs_all[idx], future_all[idx], start_all[idx], target_faced[idx], source_z[idx], config, generator
        )
        if config.end_noise_m > 0:
            obs_now = shifted(obs_now, config.end_noise_m, end_generator)
        obs_v, future_v, obs_now_v = (normaliser.encode(X).float() for X in (obs, future, obs_now))
        # (B, n, 9), (B, H, 9), (B, n, 9)
        obs_v, obs_now_v = network_views(
            obs_v, obs_now_v, returns[idx], config.network.observe_start, config.network.classifier_history
        )
        lang, stage = lang_all[idx], stage_all[idx]
        noise = torch.randn(future_v.shape, generator=generator)
        t = torch.randint(0, config.train_steps, (len(idx),), generator=generator)
        cond = network.condition(obs_v, lang, stage)
        predicted = network.denoise(ddim.add_noise(future_v, noise, t), t, cond)
        diffusion_loss = nn.functional.mse_loss(predicted, ddim.target(future_v, noise))
        end_loss = bce(network.end_logit(obs_now_v, lang, stage), end_all[idx], end_weight_all[idx])
        loss = diffusion_loss + end_loss
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        scheduler.step()
        ema.update(network)
        for key, value in (
            ("step", step),
            ("loss", loss.item()),
            ("diffusion_loss", diffusion_loss.item()),
            ("end_loss", end_loss.item()),
            ("lr", scheduler.get_last_lr()[0]),
        ):
            history[key].append(value)
        if on_step is not None:
            on_step(step, history)
    history["wall_s"] = [time.perf_counter() - started]
    history["_ema"] = ema.model
    return history
