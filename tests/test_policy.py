"""The diffusion policy: its parts against exact answers, and a small policy trained on synthetic
demonstrations reaching the held-out demos' final poses."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from policy_fixtures import TINY, synthetic_demos

from spot_pipeline.bench.train import pose_error, tilt_ok
from spot_pipeline.dataset.native import META_FILE
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import rotation_distance
from spot_pipeline.policy.conv import Downsample1d, SameConv1d, Upsample1d
from spot_pipeline.policy.data import (
    Normaliser,
    Symmetry,
    current_only,
    end_labels,
    ends_where_it_began,
    make_samples,
    read_symmetries,
    seen_start,
)
from spot_pipeline.policy.diffusion import DDIM
from spot_pipeline.policy.flat import FlatUnet, seven_bit_inputs
from spot_pipeline.policy.network import LANGUAGE_DIM, NetworkConfig, PolicyNetwork
from spot_pipeline.policy.policy import Policy, PolicyConfig
from spot_pipeline.policy.train import TrainConfig, augment, train
from spot_pipeline.policy.unet import ConditionalUnet1D


def test_the_convolutions_as_products_match_pytorchs_at_every_length():
    same, down, up = SameConv1d(6, 5, 5), Downsample1d(6), Upsample1d(6)
    for T in (1, 2, 3, 4, 7):
        x = torch.randn(3, 6, T)
        torch.testing.assert_close(same(x), torch.nn.functional.conv1d(x, same.weight, same.bias, padding=2))
        conv = torch.nn.functional.conv1d(x, down.weight, down.bias, stride=2, padding=1)
        torch.testing.assert_close(down(x), conv)
        transposed = torch.nn.functional.conv_transpose1d(x, up.weight, up.bias, stride=2, padding=1)
        torch.testing.assert_close(up(x), transposed)
    # and their gradients, which leave the upsampling contiguous
    x = torch.randn(3, 6, 2, requires_grad=True)
    grad = torch.randn(3, 6, 4)
    (ours,) = torch.autograd.grad(up(x), x, grad)
    transposed = torch.nn.functional.conv_transpose1d(x, up.weight, up.bias, stride=2, padding=1)
    (theirs,) = torch.autograd.grad(transposed, x, grad)
    torch.testing.assert_close(ours, theirs)
    assert ours.is_contiguous()


def test_a_convolution_built_for_short_sequences_keeps_only_the_taps_that_touch_data():
    """Built for 2 steps, a kernel of 5 keeps its middle 3 taps, drawn as the full kernel draws them;
    it convolves as the full kernel does, refuses longer sequences and loads a full kernel's weights."""
    torch.manual_seed(0)
    full = SameConv1d(6, 5, 5)
    torch.manual_seed(0)
    short = SameConv1d(6, 5, 5, length=2)
    assert short.weight.shape == (5, 6, 3)
    torch.testing.assert_close(short.weight, full.weight[:, :, 1:4], rtol=0, atol=0)
    for T in (1, 2):
        x = torch.randn(3, 6, T)
        torch.testing.assert_close(short(x), full(x))
    with pytest.raises(ValueError, match="longer"):
        short(torch.randn(3, 6, 3))
    other = SameConv1d(6, 5, 5)
    short.load_state_dict(other.state_dict())
    torch.testing.assert_close(short.weight, other.weight[:, :, 1:4], rtol=0, atol=0)


@pytest.mark.parametrize("down_dims", [(16, 32, 48), (32, 16)])  # (32, 16): an up block with no skip product
def test_the_flat_unet_matches_the_layered_one(down_dims):
    """Every convolution as one matrix product of flat vectors, the upsamplings taken into the next
    product: the same output for a batch of steps."""
    torch.manual_seed(0)
    unet = ConditionalUnet1D(9, 12, down_dims, 5, 16, groups=4).eval()
    with torch.no_grad():
        for norm in (m for m in unet.modules() if isinstance(m, torch.nn.GroupNorm)):
            norm.weight.normal_(1.0, 0.3), norm.bias.normal_(0.0, 0.3)  # not the identity they start as
    flat = FlatUnet(unet, 4, 9)
    x, steps, cond = torch.randn(3, 4, 9), torch.tensor([0, 40, 90]), torch.randn(3, 12)
    with torch.inference_mode():
        expected = unet(x, steps, cond)
        torch.testing.assert_close(flat(x, flat.films(steps, cond)), expected, atol=1e-5, rtol=1e-5)
        # The step and condition parts add up to the layered network's FiLM vectors, each channel's
        # repeated over its block's length.
        expected_films = [
            f.repeat_interleave(b.length, dim=1)
            for f, b in zip(unet.films(steps, cond), flat.blocks(), strict=True)
        ]
        torch.testing.assert_close(flat.films(steps, cond), torch.cat(expected_films, dim=1))


@pytest.mark.parametrize("precision, bound", [("int8", 0.03), ("float16", 0.001)])
def test_the_flat_unet_with_quantised_products_stays_close_to_the_layered_one(precision, bound):
    """8-bit weights scaled per row on 8-bit inputs (a first layer of 36 inputs), or half-precision
    weights: within 3% and 0.1% of the float32 output; twice that where a CPU without VNNI keeps the
    inputs to 7 bits (3.09% on an AMD EPYC)."""
    if precision == "int8" and seven_bit_inputs():
        bound *= 2
    torch.manual_seed(0)
    unet = ConditionalUnet1D(9, 12, (64, 128, 192), 5, 32).eval()
    x, steps, cond = torch.randn(3, 4, 9), torch.tensor([0, 40, 90]), torch.randn(3, 12)
    with torch.inference_mode():
        expected = unet(x, steps, cond)
        flat = FlatUnet(unet, 4, 9, precision=precision)
        assert all(block.first.precision == block.second.precision == precision for block in flat.blocks())
        out = flat(x, flat.films(steps, cond))
    relative = float((out - expected).norm() / expected.norm())
    assert bound / 100 < relative < bound  # rounded, so not exact, but close


def test_the_traced_sampler_predicts_what_the_eager_one_does():
    """From the second prediction of a batch size on, the quantised chain runs as one TorchScript trace;
    its end-state classifier in half precision says what the float32 one does."""
    torch.manual_seed(0)
    normaliser = Normaliser.fit(np.random.default_rng(0).uniform(-0.3, 0.3, (64, 3)))
    embedding = np.random.default_rng(1).normal(size=(1, LANGUAGE_DIM)).astype(np.float32)
    network = PolicyNetwork(TINY)
    traced, eager, exact = (
        Policy(network, PolicyConfig(TINY, trace=trace, precision=p), normaliser, {"t": "do it"}, embedding)
        for trace, p in ((True, "int8"), (False, "int8"), (False, "float32"))
    )
    history = np.repeat(np.eye(4)[None], 3, axis=0)  # (3, 4, 4)
    history[:, :3, 3] = [[0.2, 0.1, 0.0], [0.2, 0.1, 0.03], [0.19, 0.1, 0.06]]
    for batch in (history, np.stack([history] * 3)):
        for seed in range(3):  # the first eager, then traced
            future, end = traced.predict(batch, "t", seed=seed)
            future_eager, end_eager = eager.predict(batch, "t", seed=seed)
            np.testing.assert_allclose(future, future_eager, rtol=0, atol=1e-6)
            np.testing.assert_allclose(end, end_eager, rtol=0, atol=1e-6)
            np.testing.assert_allclose(end, exact.predict(batch, "t", seed=seed)[1], rtol=0, atol=1e-3)
    assert set(traced._samplers) == {1, 3} and all(traced._samplers.values())
    assert not any(eager._samplers.values())


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_ddim_with_an_exact_denoiser_recovers_the_sample(prediction):
    ddim = DDIM(100, 10, prediction)
    assert ddim.alpha_bars[0] > 0.999 and ddim.alpha_bars[-1] < 1e-3
    assert (np.diff(ddim.alpha_bars.numpy()) < 0).all()
    x0 = torch.rand(2, 4, 9) * 1.6 - 0.8

    def exact(x_t, steps):
        a = ddim.alpha_bars[steps][:, None, None]
        return (x_t - a.sqrt() * x0) / (1 - a).sqrt() if prediction == "epsilon" else x0

    torch.testing.assert_close(ddim.sample(exact, torch.randn(2, 4, 9)), x0, atol=1e-4, rtol=0)


def test_the_start_is_seen_by_its_position_and_only_where_the_task_ends_there():
    obs = torch.randn(2, 3, 9)
    seen = seen_start(obs, torch.tensor([True, False]))
    torch.testing.assert_close(seen[:, 1:], obs[:, 1:])
    torch.testing.assert_close(seen[0, 0, :3], obs[0, 0, :3])  # a kettle put back where it stood
    torch.testing.assert_close(seen[1, 0, :3], torch.zeros(3))  # a mug put on a coaster
    torch.testing.assert_close(seen[:, 0, 3:], torch.tensor([[1.0, 0, 0, 0, 1, 0]] * 2))
    pour, mug = synthetic_demos("pour-water", 2, seed=1), synthetic_demos("mug-on-coaster", 2, seed=1)
    assert ends_where_it_began(pour) and not ends_where_it_began(mug)


def test_the_classifier_sees_the_way_there_only_where_the_task_ends_where_it_began():
    obs = torch.randn(2, 4, 9)  # the start, two earlier keyframes, the current pose
    seen = current_only(obs, torch.tensor([True, False]), observe_start=True)
    torch.testing.assert_close(seen[0], obs[0])  # the kettle: put back, or not yet lifted?
    torch.testing.assert_close(seen[1, 0], obs[1, 0])
    torch.testing.assert_close(seen[1, 1:], obs[1, 3:].expand(3, 9))  # the mug: where it is now
    without_start = current_only(obs[:, 1:], torch.tensor([False, False]), observe_start=False)
    torch.testing.assert_close(without_start, obs[:, 3:].expand(2, 3, 9))


def test_poses_survive_normalisation():
    demos = synthetic_demos("pour-water", 2, seed=1)
    normaliser = Normaliser.fit(np.concatenate([d.X_TS[:, :3, 3] for d in demos]))
    X = torch.from_numpy(np.stack([d.X_TS[::7] for d in demos[:1]]))
    v = normaliser.encode(X)
    assert v.abs().max() <= 1.0
    torch.testing.assert_close(normaliser.decode(v), X)


def test_samples_at_keyframes_are_what_a_rollout_sees():
    demo = synthetic_demos("plant-in-vase", 1, seed=2)[0]
    samples = make_samples([demo], [demo.task], horizon=4, n_obs=2)
    keys = demo.keyframes
    assert len(samples) == len(demo.X_TS) and len(keys) >= 5
    i = keys[2]
    np.testing.assert_allclose(samples.obs[i], demo.X_TS[[keys[1], keys[2]]])
    np.testing.assert_allclose(
        samples.future[i], demo.X_TS[keys[3:7]] if len(keys) >= 7 else samples.future[i]
    )
    np.testing.assert_allclose(samples.obs[0], demo.X_TS[[0, 0]])
    # Between keyframes a frame is seen as at the nearer one: just past keys[j] as at keys[j], just
    # short of keys[j + 1] as at it (its next target the keyframe after, not the one it all but is).
    j = next(j for j in range(1, len(keys) - 2) if keys[j + 1] - keys[j] >= 4)
    a, b = keys[j] + 1, keys[j + 1] - 1
    np.testing.assert_allclose(samples.obs[a], demo.X_TS[[keys[j - 1], a]])
    np.testing.assert_allclose(samples.future[a, 0], demo.X_TS[keys[j + 1]])
    np.testing.assert_allclose(samples.obs[b], demo.X_TS[[keys[j], b]])
    np.testing.assert_allclose(samples.future[b, 0], demo.X_TS[keys[j + 2]])
    labels, weights = end_labels(demo)
    assert labels[-1] == 1 and labels[: keys[-2]].sum() == 0 and weights[: keys[-2] + 1].min() == 1
    # Observing the start too, every sample begins with the episode's first pose.
    with_start = make_samples([demo], [demo.task], horizon=4, n_obs=2, observe_start=True)
    np.testing.assert_allclose(with_start.obs[i], demo.X_TS[[0, keys[1], keys[2]]])
    np.testing.assert_allclose(with_start.future, samples.future)


def test_the_last_approach_just_short_of_the_end_is_left_undecided():
    demo = synthetic_demos("mug-on-coaster", 1, seed=5)[0]
    labels, weights = end_labels(demo, within_m=0.005, within_deg=5.0, unsure=2.0)
    first = int(np.argmax(demo.end_state))
    last_before = int(demo.keyframes[demo.keyframes < first][-1])
    d_m = np.linalg.norm(demo.X_TS[:, :3, 3] - demo.X_TS[first, :3, 3], axis=1)
    d_deg = np.degrees(rotation_distance(demo.X_TS[:, :3, :3], demo.X_TS[first][None, :3, :3]))
    after = np.arange(len(labels)) > last_before
    band = after & (d_m <= 0.010) & (d_deg <= 10) & ~((d_m <= 0.005) & (d_deg <= 5))
    assert band.any() and not labels[band].any()
    np.testing.assert_array_equal(weights == 0, band)
    assert weights[last_before] == 1 and labels[-1] == 1
    # unsure=1 is the old labelling, where every frame weighs, as in a task that ends where it began.
    assert end_labels(demo, unsure=1.0)[1].min() == 1
    assert make_samples([demo], [demo.task], 4, 2).end_weight.min() == 0
    assert make_samples([demo], [demo.task], 4, 2, returns={demo.task: True}).end_weight.min() == 1


@pytest.mark.parametrize("face_start", [True, False])
def test_a_symmetric_targets_samples_face_the_start_or_the_current_pose(face_start):
    demo = synthetic_demos("mug-on-coaster", 1, seed=3)[0]
    samples = make_samples([demo], [demo.task], 4, 2)
    picked = np.linspace(0, len(samples) - 1, 16).astype(int)  # from the start to the set-down
    obs, future, start = (torch.from_numpy(a[picked]) for a in (samples.obs, samples.future, samples.start))
    config = TrainConfig(
        noise_deg=0.0, noise_m=0.0, slip_fraction=0.0, network=NetworkConfig(face_start=face_start)
    )
    turned_obs, turned_future, facing_now = augment(
        obs,
        future,
        start,
        torch.ones(16, dtype=torch.bool),
        torch.zeros(16, dtype=torch.bool),
        config,
        torch.Generator().manual_seed(0),
    )
    # A symmetric target's sample is turned so that the faced pose lies on its +x axis; every pose of
    # the sample turns alike, so heights and the motion relative to the current pose stay as they were.
    turn = turned_obs[:, -1] @ torch.linalg.inv(obs[:, -1])  # (16, 4, 4)
    faced = (turn @ start)[:, :3, 3] if face_start else turned_obs[:, -1, :3, 3]
    assert (faced[:, 0] > 0).all() and faced[:, 1].abs().max() < 1e-9
    if face_start:  # one turn for the whole episode
        torch.testing.assert_close(turn, turn[:1].expand_as(turn))
    torch.testing.assert_close(turned_future[..., 2, 3], future[..., 2, 3])
    relative = torch.linalg.inv(obs[:, -1:]) @ future
    torch.testing.assert_close(torch.linalg.inv(turned_obs[:, -1:]) @ turned_future, relative)
    # The end-state classifier's copy always faces the current pose.
    now = facing_now[:, -1, :3, 3]
    assert (now[:, 0] > 0).all() and now[:, 1].abs().max() < 1e-9


def test_a_slip_turns_one_observed_pose_about_a_point_of_the_object_and_never_the_targets():
    demo = synthetic_demos("pour-water", 1, seed=3)[0]
    samples = make_samples([demo], [demo.task], 4, 2, observe_start=True)
    picked = np.arange(2000) % len(samples)
    obs, future, start = (torch.from_numpy(a[picked]) for a in (samples.obs, samples.future, samples.start))
    config = TrainConfig(noise_deg=0.0, noise_m=0.0, slip_fraction=0.5, slip_deg=20.0, slip_pivot_m=0.12)
    no = torch.zeros(len(picked), dtype=torch.bool)
    slipped_obs, same_future, classified = augment(
        obs, future, start, no, no, config, torch.Generator().manual_seed(0)
    )
    torch.testing.assert_close(same_future, future, rtol=0, atol=0)
    torch.testing.assert_close(classified, obs, rtol=0, atol=0)  # the end-state classifier sees no slip
    torch.testing.assert_close(slipped_obs[:, 0], obs[:, 0], rtol=0, atol=0)  # the start: as it was
    moved = (slipped_obs - obs).abs().amax(dim=(-2, -1)) > 1e-12  # (N, observed)
    assert moved.sum(dim=1).max() == 1  # one pose a sample at most
    assert 0.45 < moved.any(dim=1).float().mean() < 0.55
    assert moved[:, 1].any() and moved[:, 2].any()  # the previous keyframe or the current pose
    before, after = obs[moved], slipped_obs[moved]  # (M, 4, 4)
    turned = np.degrees(rotation_distance(before[:, :3, :3].numpy(), after[:, :3, :3].numpy()))
    assert turned.max() <= 20.0 + 1e-6 and turned.max() > 15.0
    # about a point at most 12 cm from the origin: the origin moves at most 2 sin(θ / 2) · 12 cm
    shifted = (after[:, :3, 3] - before[:, :3, 3]).norm(dim=-1).numpy()
    assert (shifted <= 2 * np.sin(np.radians(turned) / 2) * 0.12 + 1e-9).all() and shifted.max() > 0.01


def test_policy_reaches_held_out_final_poses(mug_policy):
    policy, _, held_out = mug_policy
    for demo in held_out:
        for seed in (0, 1):
            rollout = policy.rollout(demo.X_TS[0], "put the mug on the coaster", seed=seed)
            dt, dr = pose_error(rollout.X_TS[-1], demo.X_TS[-1], Symmetry(target_z=True))
            assert dt <= 0.02 and dr <= 10.0, (demo.name, seed, dt, dr, len(rollout.X_TS))
            assert rollout.done and len(rollout.X_TS) <= 3 * len(demo.keyframes)
            assert tilt_ok("mug-on-coaster", rollout.X_TS)


def test_end_state_fires_at_the_last_keyframe(mug_policy):
    policy, _, held_out = mug_policy
    for demo in held_out:
        keys = demo.keyframes
        p = [
            policy.end_probability(demo.X_TS[[0, keys[max(i - 1, 0)], k]], demo.task)
            for i, k in enumerate(keys)
        ]
        fired = int(np.argmax(np.array(p) > 0.95)) if max(p) > 0.95 else None
        assert fired is not None and fired >= len(keys) - 2, p


def test_a_mug_on_its_coaster_is_done_however_long_the_last_step_was(mug_policy):
    """Whether a mug is on its coaster does not depend on the way it came: the keyframer's spacing
    (a held-out mug reached by a 35 mm step, where the train demos took 15-25 mm, scored 0.75 with a
    classifier that saw the step) leaves the end state as it is."""
    policy, _, held_out = mug_policy
    assert not policy.config.network.classifier_history
    demo = held_out[0]
    X_end = demo.X_TS[-1]
    p = []
    for above_m in (0.0, 0.002, 0.02, 0.05):
        X_before = X_end.copy()
        X_before[2, 3] += above_m
        p.append(policy.end_probability(np.stack([demo.X_TS[0], X_before, X_end]), demo.task))
    assert min(p) > policy.config.end_threshold and max(p) - min(p) < 1e-6, p


def test_the_end_state_is_judged_once_the_policy_has_acted(mug_policy):
    policy, _, held_out = mug_policy
    demo = held_out[0]
    rollout = policy.rollout(demo.X_TS[-1], demo.task)  # started where the task ends
    assert rollout.end_probability[0] > policy.config.end_threshold
    assert len(rollout.X_TS) >= 2 and rollout.done


def test_a_target_the_task_may_turn_is_faced_but_not_symmetric(tmp_path):
    objects = {"source": {"name": "kettle", "symmetry": None}, "target": {"name": "mug", "symmetry": None}}
    objects["target"]["task_symmetry"] = "z"
    tasks = [{"task": "pour-water", "objects": objects}, {"task": "mug-on-coaster", "objects": {}}]
    (tmp_path / META_FILE).write_text(json.dumps({"tasks": tasks}))
    symmetries = read_symmetries(tmp_path)
    pour = symmetries["pour-water"]
    assert pour.faced and pour.target_turn and not pour.target_z  # scored and simulated as it looks
    assert not symmetries["mug-on-coaster"].faced


def test_checkpoint_round_trip_and_batched_predict(mug_policy, tmp_path):
    policy, train_demos, _ = mug_policy
    policy.save(tmp_path / "policy.safetensors")
    loaded = Policy.load(tmp_path)
    # A mug set down on a coaster does not end where it began: the start is not observed at all.
    assert loaded.returns == {"mug-on-coaster": False} and not loaded.config.network.observe_start
    history = np.stack([d.X_TS[[0, 0]] for d in train_demos[:3]])  # (3, 2, 4, 4)
    future, end = loaded.predict(history, "mug-on-coaster", seed=5)
    assert future.shape == (3, 4, 4, 4) and end.shape == (3,)
    again, end_again = policy.predict(history, "put the mug on the coaster", seed=5)
    np.testing.assert_allclose(again, future, atol=1e-6)  # the same weights, noise and text
    np.testing.assert_allclose(end_again, end, atol=1e-6)
    single, p_end = loaded.predict(history[0], "mug-on-coaster")
    assert single.shape == (4, 4, 4) and isinstance(p_end, float)
    (tmp_path / "broken.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match=r"broken\.safetensors"):
        Policy.load(tmp_path / "broken.safetensors")


def test_training_is_deterministic():
    demos = synthetic_demos("plate-into-oven", 2, seed=5)
    config = TrainConfig(network=TINY, steps=5, batch_size=16)
    a, _ = train(demos, config)
    b, _ = train(demos, config)
    for (name, x), y in zip(a.network.state_dict().items(), b.network.state_dict().values(), strict=True):
        assert torch.equal(x, y), name


def test_the_classifiers_own_augmentation_leaves_the_diffusion_as_it_was():
    """The end-state classifier's extra position noise comes from a generator of its own: the denoiser's
    weights are the same to the bit with it or without, and only the classifier's differ."""
    demos = synthetic_demos("mug-on-coaster", 2, seed=3)
    base = TrainConfig(network=TINY, steps=5, batch_size=16)
    without, _ = train(demos, dataclasses.replace(base, end_noise_m=0.0))
    with_noise, _ = train(demos, dataclasses.replace(base, end_noise_m=0.01))
    after = with_noise.network.state_dict()
    differ = [n for n, x in without.network.state_dict().items() if not torch.equal(x, after[n])]
    assert differ and all(n.startswith("classifier.") for n in differ), differ


def test_a_checkpoint_from_before_the_classifiers_view_keeps_the_history_it_was_trained_on():
    saved = dataclasses.asdict(PolicyConfig(TINY))
    assert not PolicyConfig.from_dict(saved).network.classifier_history
    del saved["network"]["classifier_history"]
    assert PolicyConfig.from_dict(saved).network.classifier_history
