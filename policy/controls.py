"""The diagnostic controls, never baselines: the shared trunk (policy/trunk_policy.py) on the simulator's
privileged object state (`state`) or on no observation at all (`blind`)."""
from __future__ import annotations

import torch
from torch import nn

from .trunk_policy import PolicyConfig, TrunkPolicy


class StatePolicy(TrunkPolicy):
    """DIAGNOSTIC CONTROL, never a baseline: the same trunk, head, language and proprio, with the
    vision tokens replaced by one token of the simulator's privileged object state (sims/libero/privileged.py).
    If this learns and the vision policy does not, the pipeline is sound and the features are weak."""

    obs_keys = ("state",)
    STATE_STD_FLOOR = 1e-2   # metres / quaternion units: a near-constant coordinate is not blown up
    REL_SCALE = 0.1          # metres: object-to-hand offsets enter the network in units of 10 cm

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        if cfg.state_dim < 1:
            raise ValueError("policy 'state' needs state_dim >= 1 (the store's object_state width)")
        e = cfg.encoders
        n_in = cfg.state_dim + 3 * len(cfg.state_pos_offsets) * (2 if cfg.state_fine_scale > 0 else 1)
        self.state_encoder = nn.Sequential(nn.Linear(n_in, e.hidden), nn.ReLU(), nn.Linear(e.hidden, e.d_repr))
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("pos_index", torch.tensor([o + k for o in cfg.state_pos_offsets for k in range(3)],
                                                       dtype=torch.long), persistent=False)

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Object state, z-scored, plus every free object's position relative to the hand (robosuite's
        `<obj>_to_eef_pos` idea, scaled by 1/REL_SCALE): grasp and release depend on that difference.
        With `state_fine_scale` (training's default 1 cm) also tanh(offset / scale): millimetres of
        misalignment above a grasp are 0.1-0.3 units here where they are 0.01-0.03 in the coarse copy
        (a hand 1 cm off the can descended onto its lid and stalled, issue 14)."""
        state = obs["state"]
        x = [(state - self.state_mean) / self.state_std]
        if len(self.pos_index):
            rel = state[:, self.pos_index].view(len(state), -1, 3) - proprio[:, None, :3]
            x.append(rel.flatten(1) / self.REL_SCALE)
            if self.cfg.state_fine_scale > 0:
                x.append(torch.tanh(rel.flatten(1) / self.cfg.state_fine_scale))
        return self.state_encoder(torch.cat(x, dim=-1))[:, None]                          # [B, 1, D]

    def set_normalization(self, proprio_mean, proprio_std, state_mean=None, state_std=None, **extra) -> None:
        super().set_normalization(proprio_mean, proprio_std)
        if state_mean is not None:
            self.state_mean.copy_(torch.as_tensor(state_mean, dtype=torch.float32))
            self.state_std.copy_(torch.as_tensor(state_std, dtype=torch.float32).clamp(min=self.STATE_STD_FLOOR))


class BlindPolicy(TrunkPolicy):
    """CONTROL: the same language, proprio, trunk and head with no observation token at all. What it
    achieves is what a task allows without seeing; a vision policy earns its images only by beating it
    on the same episodes (pipeline/stats.py: paired interval above 0)."""

    obs_keys = ()

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        pass

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return proprio.new_zeros(len(proprio), 0, self.cfg.encoders.d_repr)              # [B, 0, D]
