"""The trained policy: load a checkpoint, predict future keyframes of X_TS and the end state, roll out."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import operator
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert
from spot_pipeline.policy import language
from spot_pipeline.policy.data import Normaliser, Symmetry, facing_turns, network_views
from spot_pipeline.policy.diffusion import DDIM
from spot_pipeline.policy.flat import FlatUnet, with_dense_layers
from spot_pipeline.policy.network import POSE_DIM, NetworkConfig, PolicyNetwork

CHECKPOINT_FORMAT = "spot-policy/1"
# A prediction this small is a chain of tiny matrix products: a second thread only adds hand-offs.
SMALL_BATCH = 8


@contextlib.contextmanager
def _threads(count: int | None) -> Iterator[None]:
    previous = torch.get_num_threads()
    if count is not None:
        torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


EMBEDDINGS_KEY = "meta.language_embeddings"


@dataclass
class PolicyConfig:
    """How the policy samples and acts, stored with its weights."""

    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    train_steps: int = 100
    inference_steps: int = 10
    prediction: str = "epsilon"  # epsilon | sample
    execute: int = 1  # K: predicted keyframes executed before observing again
    end_threshold: float = 0.95  # the task counts as done (the gripper opens) above this
    precision: str = "int8"  # inference's matrix products (flat.PRECISIONS): int8 | float16 | float32
    trace: bool = True  # the sampler traced by TorchScript (Policy._sampler); float32 products cannot be

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        """From `dataclasses.asdict` output."""
        # A checkpoint from before the start pose was observed did without it; one from before the
        # classifier's view was a choice showed it every task's history.
        network = {"observe_start": False, "face_start": False, "classifier_history": True, **d["network"]}
        d = dict(d)
        if "int8" in d:  # from before the precision was a choice of three
            d["precision"] = "int8" if d.pop("int8") else "float32"
        return cls(**{**d, "network": NetworkConfig(**network)})


@dataclass
class Rollout:
    """An open-loop rollout on the model's own predictions."""

    X_TS: np.ndarray  # (N, 4, 4): the start, then every executed keyframe
    end_probability: np.ndarray  # (N,): at each of those poses
    predictions: list[np.ndarray]  # each step's (H, 4, 4) prediction
    done: bool  # the end state fired before the step limit


class _Sampler(nn.Module):
    """The condition, the DDIM chain over the flat UNet and the end-state classifier: one module, so
    that a trace keeps the network's weights as its own rather than as constants."""

    def __init__(self, network: PolicyNetwork, flat: FlatUnet, step_films: torch.Tensor, ddim: DDIM) -> None:
        super().__init__()
        if flat.out.precision != "float32":
            # A copy whose encoders and classifier run their single-row products through the quantised
            # kernels too, in half precision (close enough for the 0.95 the end state fires at); MKL's
            # take some 50 µs each. The UNet is shared, not copied: the flat one runs instead.
            network = copy.deepcopy(network, {id(network.unet): network.unet})
            with_dense_layers(network, "float16", keep=(network.unet,))
        self.network, self.flat, self.step_films, self.ddim = network, flat, step_films, ddim

    def forward(
        self,
        obs: torch.Tensor,
        obs_now: torch.Tensor,
        language: torch.Tensor,
        stages: torch.Tensor,
        noise: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs and obs_now (B, observed, 9), language (B, 384), stages (B,), noise (B, H, 9) → the clean
        sample (B, H, 9) and the end logit (B,)."""
        net = self.network
        cond = net.condition(obs, language, stages)  # (B, G)
        films = (self.flat.cond_films(cond)[None] + self.step_films[:, None]).unbind(0)  # S × (B, Σ 2·C·T)
        step = iter(films)  # in the order of ddim.timesteps, as the chain runs
        clean = self.ddim.sample(lambda x, _: self.flat(x, next(step)), noise)
        return clean, net.end_logit(obs_now, language, stages)


class Policy:
    """A diffusion policy over source-in-target keyframes, with its end-state classifier."""

    def __init__(
        self,
        network: PolicyNetwork,
        config: PolicyConfig,
        normaliser: Normaliser,
        tasks: dict[str, str],
        embeddings: np.ndarray,
        meta: dict | None = None,
        symmetries: dict[str, Symmetry] | None = None,
        returns: dict[str, bool] | None = None,
    ) -> None:
        self.network = network.eval()
        self.symmetries = dict(symmetries or {})  # task name → Symmetry
        self.returns = dict(returns or {})  # task name → whether its demos end where they began
        self.config = config
        self.normaliser = normaliser
        self.tasks = dict(tasks)  # task name → description, in training order
        self._embeddings = {d: e for d, e in zip(tasks.values(), embeddings, strict=True)}
        self.meta = meta or {}
        self.ddim = DDIM(config.train_steps, config.inference_steps, config.prediction)
        self._flat: tuple[int, _Sampler] | None = None
        self._parameters: list[torch.Tensor] | None = None
        self._samplers: dict[int, Callable | None] = {}  # batch size → the traced sampler of this _flat

    # --- persistence ---------------------------------------------------------------------------

    def save(self, path: Path) -> None:
        """One safetensors file: the weights, the training tasks' embeddings, and as metadata the
        config, the normalisation statistics, the tasks and whatever `meta` holds."""
        tensors = {k: v.detach().contiguous() for k, v in self.network.state_dict().items()}
        tensors[EMBEDDINGS_KEY] = torch.from_numpy(
            np.stack([self._embeddings[d] for d in self.tasks.values()])
        )
        metadata = {
            "format": CHECKPOINT_FORMAT,
            "config": json.dumps(dataclasses.asdict(self.config)),
            "normaliser": json.dumps(self.normaliser.to_dict()),
            "tasks": json.dumps(self.tasks),
            "symmetries": json.dumps({k: dataclasses.asdict(v) for k, v in self.symmetries.items()}),
            "returns_to_start": json.dumps(self.returns),
            "meta": json.dumps(self.meta),
        }
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(path), metadata=metadata)

    @classmethod
    def load(cls, path: str | Path) -> Policy:
        """A policy from a checkpoint written by `save`; InputError when it is not one."""
        path = Path(path)
        if path.is_dir():
            path = path / "policy.safetensors"
        if not path.is_file():
            raise InputError(path, "no policy checkpoint here")
        try:
            from safetensors import safe_open

            with safe_open(str(path), "pt") as f:
                metadata = f.metadata() or {}
            tensors = load_file(str(path))
        except Exception as exc:  # safetensors raises its own error types for damaged files
            raise InputError(path, f"not a readable safetensors file ({exc})") from None
        if metadata.get("format") != CHECKPOINT_FORMAT:
            raise InputError(path, f"not a spot-pipeline policy (format {metadata.get('format')!r})")
        config = PolicyConfig.from_dict(json.loads(metadata["config"]))
        network = PolicyNetwork(config.network)
        embeddings = tensors.pop(EMBEDDINGS_KEY).numpy()
        network.load_state_dict(tensors)
        return cls(
            network,
            config,
            Normaliser.from_dict(json.loads(metadata["normaliser"])),
            json.loads(metadata["tasks"]),
            embeddings,
            json.loads(metadata["meta"]),
            {k: Symmetry(**v) for k, v in json.loads(metadata.get("symmetries", "{}")).items()},
            json.loads(metadata.get("returns_to_start", "{}")),
        )

    # --- inference -----------------------------------------------------------------------------

    def embedding(self, task: str) -> np.ndarray:
        """(384,) embedding of a task name or description (a new text goes through MiniLM)."""
        text = self.tasks.get(task, task)
        if text not in self._embeddings:
            self._embeddings[text] = language.embed([text])[0]
        return self._embeddings[text]

    def _task_name(self, task: str) -> str:
        """The training task a name or description refers to ('' for a new text)."""
        if task in self.tasks:
            return task
        return next((name for name, text in self.tasks.items() if text == task), "")

    def _history(
        self, history: np.ndarray, tasks: list[str]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, n, 4, 4) or (n, 4, 4) poses since the episode's start → the first (when the network
        observes the start) and the last n_obs (padded with the earliest), turned to face the start or the
        current pose for a symmetric target, encoded (B, observed, 9); the same facing the current pose,
        for the end-state classifier (B, observed, 9); and the first turns (B, 4, 4)."""
        h = np.asarray(history, dtype=np.float64)
        if h.ndim == 3:
            h = h[None]
        n_obs = self.config.network.n_obs
        if h.shape[1] < n_obs:
            h = np.concatenate([np.repeat(h[:, :1], n_obs - h.shape[1], axis=1), h], axis=1)
        poses = torch.from_numpy(h[:, -n_obs:])
        if self.config.network.observe_start:
            poses = torch.cat([torch.from_numpy(h[:, :1]), poses], dim=1)
        symmetric = torch.tensor(
            [self.symmetries.get(self._task_name(t), Symmetry()).faced for t in tasks]
        ).expand(len(poses))
        start = torch.from_numpy(h[:, 0])
        turn, turn_now = facing_turns(start, poses[:, -1], symmetric, self.config.network.face_start)
        encoded = [self.normaliser.encode(X[:, None] @ poses).float() for X in (turn, turn_now)]
        returns = torch.tensor([self.returns.get(self._task_name(t), False) for t in tasks]).expand(len(h))
        network = self.config.network
        obs, obs_now = network_views(*encoded, returns, network.observe_start, network.classifier_history)
        return obs, obs_now, turn

    def _flat_sampler(self) -> _Sampler:
        """The sampler over the flattened UNet, with the FiLM parts from every inference step, made
        again when the weights have changed (an optimiser step or a load updates them in place)."""
        if self._parameters is None:  # walking the modules for them costs as much as a UNet pass
            self._parameters = list(self.network.parameters())
        version = sum(map(operator.attrgetter("_version"), self._parameters))
        if self._flat is None or self._flat[0] != version:
            flat = FlatUnet(self.network.unet, self.config.network.horizon, POSE_DIM, self.config.precision)
            step_films = flat.step_films(torch.tensor(self.ddim.timesteps()))  # (S, Σ 2·C·T)
            self._flat = (version, _Sampler(self.network, flat, step_films, self.ddim))
            self._samplers = {}
        return self._flat[1]

    def _sampler(self, inputs: tuple[torch.Tensor, ...]) -> Callable:
        """sample(obs, obs_now, language, stages, noise) → clean (B, H, 9) and the end logit (B,): the
        condition, the DDIM chain over the flat UNet and the classifier. With quantised products and a
        small batch, traced (TorchScript) at the second prediction of a batch size (the first runs
        eagerly): a prediction is some 1200 small operations, which the interpreter dispatches in about
        three quarters of Python's time, and the trace (a second or so) pays only where predictions
        repeat. The float32 products go through NumPy, which a trace cannot follow."""
        sample = self._flat_sampler()
        B = len(inputs[0])
        if not (self.config.trace and sample.flat.out.precision != "float32" and B <= SMALL_BATCH):
            return sample
        if B not in self._samplers:
            self._samplers[B] = None
            return sample
        if self._samplers[B] is None:
            # TorchScript is deprecated in favour of torch.compile, which on CPU needs a C++ compiler at
            # run time; torch is pinned, and where a later one drops the trace the chain runs eagerly.
            trace = getattr(torch.jit, "trace", None)
            if trace is None:
                return sample
            with warnings.catch_warnings():  # the trace fixes the batch size and the steps: as meant
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                warnings.simplefilter("ignore", DeprecationWarning)
                self._samplers[B] = trace(sample, inputs, check_trace=False)
        return self._samplers[B]

    def predict(
        self,
        history_X_TS: np.ndarray,
        task: str | list[str],
        stage: int | np.ndarray = 0,
        seed: int | None = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Future keyframes and the end-state probability from the recent source-in-target poses.

        history_X_TS (n, 4, 4) or batched (B, n, 4, 4), the current pose last → future (H, 4, 4) and a
        float, or (B, H, 4, 4) and (B,)."""
        batched = np.ndim(history_X_TS) == 4
        B = len(history_X_TS) if batched else 1
        with torch.inference_mode(), _threads(1 if B <= SMALL_BATCH else None):
            future, end = self._predict(history_X_TS, task, stage, seed, B)
        return (future, end) if batched else (future[0], float(end[0]))

    def _predict(self, history_X_TS, task, stage, seed, B: int) -> tuple[np.ndarray, np.ndarray]:
        texts = [task] * B if isinstance(task, str) else list(task)
        obs, obs_now, turn = self._history(history_X_TS, texts)  # (B, observed, 9) ×2, (B, 4, 4)
        lang = torch.from_numpy(np.stack([self.embedding(t) for t in texts]))  # (B, 384)
        stages = torch.as_tensor(np.broadcast_to(stage, (B,)).astype(np.int64))
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        noise = torch.randn((B, self.config.network.horizon, 9), generator=generator)
        inputs = (obs, obs_now, lang, stages, noise)
        clean, end_logit = self._sampler(inputs)(*inputs)  # (B, H, 9), (B,)
        future = torch.from_numpy(invert(turn.numpy()))[:, None] @ self.normaliser.decode(clean)
        return future.numpy(), torch.sigmoid(end_logit).double().numpy()  # (B, H, 4, 4), (B,)

    def end_probability(self, history_X_TS: np.ndarray, task: str, stage: int = 0) -> float:
        """The end-state probability alone (no sampling)."""
        with torch.inference_mode():
            _, obs_now, _ = self._history(history_X_TS, [task])
            lang = torch.from_numpy(self.embedding(task)[None])
            # the classifier that `predict` runs, so that both say the same
            logit = self._flat_sampler().network.end_logit(obs_now, lang, torch.tensor([stage]))
        return float(torch.sigmoid(logit)[0])

    def rollout(
        self, start_X_TS: np.ndarray, task: str, max_steps: int = 30, seed: int = 0, stage: int = 0
    ) -> Rollout:
        """Predict → execute K → repeat, on the model's own output, until the end state fires.

        The end state is judged once the policy has acted: a task whose end is where it started (a
        kettle put back after the pour) would otherwise be over before it began."""
        poses = [np.asarray(start_X_TS, dtype=np.float64)]
        ends = [self.end_probability(np.stack(poses), task, stage)]
        predictions = []
        done = False
        for step in range(max_steps):
            if done:
                break
            future, _ = self.predict(np.stack(poses), task, stage, seed=seed + step)
            predictions.append(future)
            for X in future[: self.config.execute]:
                poses.append(X)
                ends.append(self.end_probability(np.stack(poses), task, stage))
                if ends[-1] > self.config.end_threshold:
                    done = True
                    break
        return Rollout(np.stack(poses), np.array(ends), predictions, done)
