"""Policy networks for the shared swarm policy: a plain MLP on the flat observation, or a
permutation-invariant neighbour encoder (deep set or attention) in front of it.

The deep set reads the observation spec's layout: each neighbour slot (relative position, relative
velocity, mask bit) goes through one shared small network phi; the filled slots' outputs are pooled with a
masked mean and a masked max, so the result does not depend on which slot a neighbour landed in, nor on
how many slots are filled; the pooled vector joins the rest of the observation.

The attention encoder differs in two ways. Each slot is encoded together with the drone's own context
(the rest of the observation: own velocity, rays, boundary, leader vector, role), so a slot's encoding
can say how that neighbour relates to the drone's situation (is it between me and the leader, is it in
my way) rather than only where it is; and besides the masked mean and max, a few heads pool the slots
with a softmax over learned scores, which can pick out one neighbour (the predecessor a leader-follower
chain follows), something a mean or max over all slots represents poorly.

The attention encoder also sees each slot's distance and inverse distances of slots and rays: the
flocking terms a policy has to reproduce grow like one over the clearance near contact (separation from
a neighbour, repulsion from an obstacle a ray sees), and a tanh network on distances normalised by the
sensing radius would have to fit that steep curve from inputs that barely move;
`INVERSE_SCALE / max(d, INVERSE_FLOOR)` (normalised units) hands it over directly.
"""

from __future__ import annotations

import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from flightstack.observation import ObservationSpec

INVERSE_SCALE = 0.1  # inverse-distance features: 0.1 / d, d normalised (by the sensing radius or ray range)
INVERSE_FLOOR = 0.02  # ... capped at 5 (d below 2 % of the radius: 4 cm at 2 m)


def inverse(distance: torch.Tensor) -> torch.Tensor:
    return INVERSE_SCALE / distance.clamp(min=INVERSE_FLOOR)


def _rest_size(spec: ObservationSpec) -> int:
    """Entries of the observation outside the neighbour slots and their mask."""
    return spec.size - 2 * spec.neighbour_slots * spec.dims - spec.neighbour_slots


class _SlotEncoder(BaseFeaturesExtractor):
    """What both encoders share: the slot layout of the spec, splitting an observation into its slots and
    the rest, and the masked mean and max over filled slots."""

    def __init__(self, observation_space, spec: ObservationSpec, features_dim: int) -> None:
        super().__init__(observation_space, features_dim=features_dim)
        slices = spec.slices()
        self.k, self.dims = spec.neighbour_slots, spec.dims
        self.position = slices["neighbour_position"]
        self.velocity = slices["neighbour_velocity"]
        self.mask = slices["neighbour_mask"]
        self.rays = slices["rays"]
        keep = torch.ones(spec.size, dtype=torch.bool)
        for block in (self.position, self.velocity, self.mask):
            keep[block] = False
        self.register_buffer("rest_index", torch.nonzero(keep).squeeze(1), persistent=False)

    def split(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(position (B, K, dims), velocity (B, K, dims), mask (B, K, 1) 1 for a filled slot, rest (B, R))."""
        batch = obs.shape[0]
        position = obs[:, self.position].reshape(batch, self.k, self.dims)
        velocity = obs[:, self.velocity].reshape(batch, self.k, self.dims)
        return position, velocity, obs[:, self.mask].unsqueeze(-1), obs.index_select(1, self.rest_index)

    @staticmethod
    def pool(encoded: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Masked mean and max of slot encodings (B, K, W) already multiplied by the mask; zeros when no
        slot is filled. Empty slots cannot win the max (pushed to -1, tanh's floor)."""
        mean = encoded.sum(dim=1) / mask.sum(dim=1).clamp(min=1.0)
        maximum = torch.where(mask > 0.5, encoded, torch.full_like(encoded, -1.0)).amax(dim=1)
        return mean, maximum * (mask.sum(dim=1) > 0)


class DeepSetExtractor(_SlotEncoder):
    def __init__(self, observation_space, spec_metadata: dict[str, str], width: int = 64) -> None:
        spec = ObservationSpec.from_metadata(spec_metadata)
        super().__init__(observation_space, spec, features_dim=_rest_size(spec) + 2 * width)
        self.phi = nn.Sequential(nn.Linear(2 * spec.dims, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        position, velocity, mask, rest = self.split(obs)
        mean, maximum = self.pool(self.phi(torch.cat([position, velocity], dim=-1)) * mask, mask)
        return torch.cat([rest, mean, maximum], dim=1)


class AttentionExtractor(_SlotEncoder):
    def __init__(self, observation_space, spec_metadata: dict[str, str], width: int = 64, heads: int = 2) -> None:
        spec = ObservationSpec.from_metadata(spec_metadata)
        context = _rest_size(spec) + spec.rays
        super().__init__(observation_space, spec, features_dim=context + (2 + heads) * width)
        self.heads, self.width = heads, width
        slot = 2 * spec.dims + 2  # relative position and velocity, distance, inverse distance
        self.phi = nn.Sequential(nn.Linear(slot + context, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh())
        self.score = nn.Linear(width, heads)
        self.value = nn.Linear(width, heads * width)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        position, velocity, mask, rest = self.split(obs)
        batch = obs.shape[0]
        distance = torch.linalg.vector_norm(position, dim=-1, keepdim=True)
        own = torch.cat([rest, inverse(obs[:, self.rays])], dim=1)
        context = own.unsqueeze(1).expand(batch, self.k, own.shape[1])
        encoded = self.phi(torch.cat([position, velocity, distance, inverse(distance), context], dim=-1)) * mask
        mean, maximum = self.pool(encoded, mask)
        # softmax over the filled slots per head; with none filled every weight is zero, not NaN
        scores = self.score(encoded).masked_fill(mask < 0.5, -1e9)  # (B, K, H)
        weights = torch.softmax(scores, dim=1) * mask
        values = self.value(encoded).reshape(batch, self.k, self.heads, self.width)
        pooled = (weights.unsqueeze(-1) * values).sum(dim=1).reshape(batch, self.heads * self.width)
        return torch.cat([own, mean, maximum, pooled], dim=1)


ENCODERS = {"deepset": DeepSetExtractor, "attention": AttentionExtractor}


def policy_kwargs(policy, spec: ObservationSpec) -> dict:
    """SB3 policy_kwargs for a PolicyConfig (train.py): separate actor and critic heads of net_arch."""
    arch = list(policy.net_arch)
    kwargs: dict = {"net_arch": {"pi": arch, "vf": arch}, "activation_fn": nn.Tanh}
    if policy.encoder in ENCODERS:
        kwargs["features_extractor_class"] = ENCODERS[policy.encoder]
        kwargs["features_extractor_kwargs"] = {"spec_metadata": spec.to_metadata(), "width": policy.deepset_width}
    return kwargs
