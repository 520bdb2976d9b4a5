"""The permutation-invariant neighbour encoders (deep set, attention): invariant to which slot a
neighbour landed in, blind to empty slots, sized as documented, and still sensitive to where a filled
slot's neighbour is; the attention encoder's slots also depend on the drone's own context."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from flightstack.observation import ObservationSpec
from sim_bullet.policy_net import AttentionExtractor, DeepSetExtractor, inverse, policy_kwargs
from sim_bullet.train import PolicyConfig

WIDTH = 8


@pytest.fixture(params=[2, 3], ids=["2d", "3d"])
def spec(request: pytest.FixtureRequest) -> ObservationSpec:
    return ObservationSpec(neighbour_slots=4, rays=3, dims=request.param)


HEADS = 2
ENCODERS = {"deepset": DeepSetExtractor, "attention": AttentionExtractor}


@pytest.fixture(params=sorted(ENCODERS))
def encoder(request: pytest.FixtureRequest) -> str:
    return request.param


def extractor(spec: ObservationSpec, encoder: str = "deepset") -> DeepSetExtractor | AttentionExtractor:
    torch.manual_seed(0)
    space = spaces.Box(-np.inf, np.inf, (spec.size,), dtype=np.float32)
    return ENCODERS[encoder](space, spec.to_metadata(), width=WIDTH).eval()


def pooled_width(encoder: str) -> int:
    """Width of the pooled part at the end of the features: mean and max, and the attention heads."""
    return (2 + (HEADS if encoder == "attention" else 0)) * WIDTH


def observations(spec: ObservationSpec, batch: int = 16, seed: int = 0) -> np.ndarray:
    """Random observations with a random set of filled slots per row (row 0 has none, row 1 all of them);
    empty slots hold zeros, as build_observations writes them."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, (batch, spec.size)).astype(np.float32)
    where = spec.slices()
    mask = rng.random((batch, spec.neighbour_slots)) < 0.6
    mask[0], mask[1] = False, True
    obs[:, where["neighbour_mask"]] = mask
    for block in ("neighbour_position", "neighbour_velocity"):
        values = obs[:, where[block]].reshape(batch, spec.neighbour_slots, spec.dims)
        obs[:, where[block]] = (values * mask[..., None]).reshape(batch, -1)
    return obs


def features(net: DeepSetExtractor, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return net(torch.as_tensor(obs)).numpy()


def permute_slots(spec: ObservationSpec, obs: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The same observations with slot order[m] moved to slot m, in position, velocity and mask alike."""
    out = obs.copy()
    where = spec.slices()
    k, d = spec.neighbour_slots, spec.dims
    for block in ("neighbour_position", "neighbour_velocity"):
        out[:, where[block]] = obs[:, where[block]].reshape(-1, k, d)[:, order].reshape(len(obs), -1)
    out[:, where["neighbour_mask"]] = obs[:, where["neighbour_mask"]][:, order]
    return out


def rest_of(spec: ObservationSpec, obs: np.ndarray) -> np.ndarray:
    where = spec.slices()
    neighbour_blocks = ("neighbour_position", "neighbour_velocity", "neighbour_mask")
    return np.concatenate([obs[:, where[n]] for n, _ in spec.layout() if n not in neighbour_blocks], axis=1)


def test_features_are_the_rest_of_the_observation_then_the_pooled_neighbours(spec, encoder) -> None:
    net = extractor(spec, encoder)
    obs = observations(spec)
    kept = rest_of(spec, obs)
    if encoder == "attention":  # the drone's context: the rest, then the rays' inverse distances
        kept = np.concatenate([kept, inverse(torch.as_tensor(obs[:, spec.slices()["rays"]])).numpy()], axis=1)
    assert net.features_dim == kept.shape[1] + pooled_width(encoder)
    out = features(net, obs)
    assert out.shape == (len(obs), net.features_dim)
    np.testing.assert_array_equal(out[:, : kept.shape[1]], kept)  # passed through unchanged, in layout order


def test_output_is_invariant_to_permuting_the_neighbour_slots(spec, encoder) -> None:
    net = extractor(spec, encoder)
    obs = observations(spec)
    reference = features(net, obs)
    k = spec.neighbour_slots
    for order in (np.arange(k)[::-1], np.roll(np.arange(k), 1), np.array([2, 0, 3, 1])):
        permuted = permute_slots(spec, obs, order)
        assert not np.array_equal(permuted, obs)
        np.testing.assert_allclose(features(net, permuted), reference, rtol=0, atol=1e-6)


def test_whatever_empty_slots_hold_is_ignored(spec, encoder) -> None:
    net = extractor(spec, encoder)
    obs = observations(spec)
    reference = features(net, obs)
    where = spec.slices()
    k, d = spec.neighbour_slots, spec.dims
    empty = obs[:, where["neighbour_mask"]] < 0.5
    rng = np.random.default_rng(2)
    garbage = obs.copy()
    for block in ("neighbour_position", "neighbour_velocity"):
        values = garbage[:, where[block]].reshape(len(obs), k, d)
        noise = rng.uniform(-5.0, 5.0, values.shape).astype(np.float32)
        garbage[:, where[block]] = np.where(empty[..., None], noise, values).reshape(len(obs), -1)
    assert not np.array_equal(garbage, obs)
    np.testing.assert_allclose(features(net, garbage), reference, rtol=0, atol=1e-6)


def test_no_neighbours_pool_to_zeros(spec, encoder) -> None:
    net = extractor(spec, encoder)
    out = features(net, observations(spec))
    assert np.isfinite(out).all()
    pooled = out[0, net.features_dim - pooled_width(encoder) :]  # row 0 has no filled slot
    np.testing.assert_array_equal(pooled, np.zeros(pooled_width(encoder), dtype=np.float32))


def test_moving_a_filled_slots_neighbour_changes_the_output(spec, encoder) -> None:
    net = extractor(spec, encoder)
    obs = observations(spec)
    start = net.features_dim - pooled_width(encoder)
    reference = features(net, obs)
    moved = obs.copy()
    position = spec.slices()["neighbour_position"]
    moved[1, position.start : position.start + spec.dims] += 0.3  # row 1: every slot filled; move slot 0
    out = features(net, moved)
    assert np.abs(out[1, start:] - reference[1, start:]).max() > 1e-4
    np.testing.assert_array_equal(out[1, :start], reference[1, :start])
    np.testing.assert_array_equal(np.delete(out, 1, axis=0), np.delete(reference, 1, axis=0))


def test_attention_reads_each_neighbour_with_the_drones_own_context(spec) -> None:
    # Changing only the leader block (the drone's context) changes the pooled neighbours, not only the rest:
    # the deep set pools the same slots to the same vector whatever the context.
    obs = observations(spec)
    changed = obs.copy()
    changed[:, spec.slices()["leader"]] += 0.25
    for encoder, moves in (("attention", True), ("deepset", False)):
        net = extractor(spec, encoder)
        start = net.features_dim - pooled_width(encoder)
        delta = np.abs(features(net, changed)[1, start:] - features(net, obs)[1, start:]).max()
        assert (delta > 1e-4) == moves, (encoder, delta)


def test_attention_heads_weigh_the_filled_slots_by_a_softmax(spec) -> None:
    # With one filled slot every head's weight is 1 on it: the heads pool exactly that slot's value vector.
    net = extractor(spec, "attention")
    obs = observations(spec)
    where = spec.slices()
    k, d = spec.neighbour_slots, spec.dims
    one = obs[:1].copy()
    one[:, where["neighbour_mask"]] = np.eye(k, dtype=np.float32)[2]
    position = np.random.default_rng(5).uniform(-1, 1, (2, d)).astype(np.float32)
    for b, block in enumerate(("neighbour_position", "neighbour_velocity")):
        values = np.zeros((k, d), dtype=np.float32)
        values[2] = position[b]
        one[:, where[block]] = values.reshape(1, -1)
    with torch.no_grad():
        x = torch.as_tensor(one)
        context = torch.cat([x.index_select(1, net.rest_index), inverse(x[:, net.rays])], dim=1)
        p = torch.as_tensor(position[0]).reshape(1, d)
        distance = torch.linalg.vector_norm(p, dim=-1, keepdim=True)
        slot = torch.cat([p, torch.as_tensor(position[1]).reshape(1, d), distance, inverse(distance), context], 1)
        value = net.value(net.phi(slot)).numpy().reshape(-1)
    np.testing.assert_allclose(features(net, one)[0, -HEADS * WIDTH :], value, rtol=0, atol=1e-6)


def test_policy_kwargs_choose_the_encoder(spec: ObservationSpec) -> None:
    mlp = policy_kwargs(PolicyConfig(encoder="mlp", net_arch=(16, 16)), spec)
    assert mlp["net_arch"] == {"pi": [16, 16], "vf": [16, 16]}
    assert "features_extractor_class" not in mlp
    deepset = policy_kwargs(PolicyConfig(encoder="deepset", net_arch=(16,), deepset_width=12), spec)
    assert deepset["features_extractor_class"] is DeepSetExtractor
    assert deepset["features_extractor_kwargs"] == {"spec_metadata": spec.to_metadata(), "width": 12}
    attention = policy_kwargs(PolicyConfig(encoder="attention", net_arch=(16,), deepset_width=12), spec)
    assert attention["features_extractor_class"] is AttentionExtractor
