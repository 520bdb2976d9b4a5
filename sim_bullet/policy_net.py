"""Policy networks for the shared swarm policy: a plain MLP on the flat observation, or a
permutation-invariant neighbour encoder (deep set) in front of it.

The deep set reads the observation spec's layout: each neighbour slot (relative position, relative
velocity, mask bit) goes through one shared small network phi; the filled slots' outputs are pooled with a
masked mean and a masked max, so the result does not depend on which slot a neighbour landed in, nor on
how many slots are filled; the pooled vector joins the rest of the observation.
"""

from __future__ import annotations

import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from flightstack.observation import ObservationSpec


class DeepSetExtractor(BaseFeaturesExtractor):
    def __init__(self, observation_space, spec_metadata: dict[str, str], width: int = 64) -> None:
        spec = ObservationSpec.from_metadata(spec_metadata)
        slices = spec.slices()
        rest = spec.size - 2 * spec.neighbour_slots * spec.dims - spec.neighbour_slots
        super().__init__(observation_space, features_dim=rest + 2 * width)
        self.k, self.dims = spec.neighbour_slots, spec.dims
        self.position = slices["neighbour_position"]
        self.velocity = slices["neighbour_velocity"]
        self.mask = slices["neighbour_mask"]
        keep = torch.ones(spec.size, dtype=torch.bool)
        for block in (self.position, self.velocity, self.mask):
            keep[block] = False
        self.register_buffer("rest_index", torch.nonzero(keep).squeeze(1), persistent=False)
        self.phi = nn.Sequential(nn.Linear(2 * spec.dims, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[0]
        position = obs[:, self.position].reshape(batch, self.k, self.dims)
        velocity = obs[:, self.velocity].reshape(batch, self.k, self.dims)
        mask = obs[:, self.mask].unsqueeze(-1)  # (B, K, 1), 1 for a filled slot
        encoded = self.phi(torch.cat([position, velocity], dim=-1)) * mask
        count = mask.sum(dim=1).clamp(min=1.0)
        mean = encoded.sum(dim=1) / count
        # masked max: empty slots cannot win (their encoding is pushed to -1, tanh's floor)
        maximum = torch.where(mask > 0.5, encoded, torch.full_like(encoded, -1.0)).amax(dim=1)
        maximum = maximum * (mask.sum(dim=1) > 0)
        return torch.cat([obs.index_select(1, self.rest_index), mean, maximum], dim=1)


def policy_kwargs(policy, spec: ObservationSpec) -> dict:
    """SB3 policy_kwargs for a PolicyConfig (train.py): separate actor and critic heads of net_arch."""
    arch = list(policy.net_arch)
    kwargs: dict = {"net_arch": {"pi": arch, "vf": arch}, "activation_fn": nn.Tanh}
    if policy.encoder == "deepset":
        kwargs["features_extractor_class"] = DeepSetExtractor
        kwargs["features_extractor_kwargs"] = {"spec_metadata": spec.to_metadata(), "width": policy.deepset_width}
    return kwargs
