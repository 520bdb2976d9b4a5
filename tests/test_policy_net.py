"""The deep-set neighbour encoder: invariant to which slot a neighbour landed in, blind to empty slots,
sized rest + 2 * width, and still sensitive to where a filled slot's neighbour is."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from flightstack.observation import ObservationSpec
from sim_bullet.policy_net import DeepSetExtractor, policy_kwargs
from sim_bullet.train import PolicyConfig

WIDTH = 8


@pytest.fixture(params=[2, 3], ids=["2d", "3d"])
def spec(request: pytest.FixtureRequest) -> ObservationSpec:
    return ObservationSpec(neighbour_slots=4, rays=3, dims=request.param)


def extractor(spec: ObservationSpec) -> DeepSetExtractor:
    torch.manual_seed(0)
    space = spaces.Box(-np.inf, np.inf, (spec.size,), dtype=np.float32)
    return DeepSetExtractor(space, spec.to_metadata(), width=WIDTH).eval()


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


def test_features_dim_is_the_rest_of_the_observation_plus_mean_and_max(spec: ObservationSpec) -> None:
    net = extractor(spec)
    rest = spec.size - 2 * spec.neighbour_slots * spec.dims - spec.neighbour_slots
    assert net.features_dim == rest + 2 * WIDTH
    obs = observations(spec)
    out = features(net, obs)
    assert out.shape == (len(obs), rest + 2 * WIDTH)
    where = spec.slices()
    neighbour_blocks = ("neighbour_position", "neighbour_velocity", "neighbour_mask")
    kept = np.concatenate([obs[:, where[n]] for n, _ in spec.layout() if n not in neighbour_blocks], axis=1)
    np.testing.assert_array_equal(out[:, :rest], kept)  # the rest passes through unchanged, in layout order


def test_output_is_invariant_to_permuting_the_neighbour_slots(spec: ObservationSpec) -> None:
    net = extractor(spec)
    obs = observations(spec)
    reference = features(net, obs)
    k = spec.neighbour_slots
    for order in (np.arange(k)[::-1], np.roll(np.arange(k), 1), np.array([2, 0, 3, 1])):
        permuted = permute_slots(spec, obs, order)
        assert not np.array_equal(permuted, obs)
        np.testing.assert_allclose(features(net, permuted), reference, rtol=0, atol=1e-6)


def test_whatever_empty_slots_hold_is_ignored(spec: ObservationSpec) -> None:
    net = extractor(spec)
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


def test_no_neighbours_pool_to_zeros(spec: ObservationSpec) -> None:
    net = extractor(spec)
    rest = net.features_dim - 2 * WIDTH
    pooled = features(net, observations(spec))[0, rest:]  # row 0 has no filled slot
    np.testing.assert_array_equal(pooled, np.zeros(2 * WIDTH, dtype=np.float32))


def test_moving_a_filled_slots_neighbour_changes_the_output(spec: ObservationSpec) -> None:
    net = extractor(spec)
    obs = observations(spec)
    rest = net.features_dim - 2 * WIDTH
    reference = features(net, obs)
    moved = obs.copy()
    position = spec.slices()["neighbour_position"]
    moved[1, position.start : position.start + spec.dims] += 0.3  # row 1: every slot filled; move slot 0
    out = features(net, moved)
    assert np.abs(out[1, rest:] - reference[1, rest:]).max() > 1e-4
    np.testing.assert_array_equal(out[1, :rest], reference[1, :rest])
    np.testing.assert_array_equal(np.delete(out, 1, axis=0), np.delete(reference, 1, axis=0))


def test_policy_kwargs_choose_the_encoder(spec: ObservationSpec) -> None:
    mlp = policy_kwargs(PolicyConfig(encoder="mlp", net_arch=(16, 16)), spec)
    assert mlp["net_arch"] == {"pi": [16, 16], "vf": [16, 16]}
    assert "features_extractor_class" not in mlp
    deepset = policy_kwargs(PolicyConfig(encoder="deepset", net_arch=(16,), deepset_width=12), spec)
    assert deepset["features_extractor_class"] is DeepSetExtractor
    assert deepset["features_extractor_kwargs"] == {"spec_metadata": spec.to_metadata(), "width": 12}
