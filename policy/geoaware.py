"""GeoAware policy: frozen-backbone tokens -> projector -> GPT trunk with language, proprio and a
learned ACTION token -> action head.

Token order into the trunk: [lang, agentview, wrist, proprio, ACTION]; with the causal mask the
ACTION token (last) attends to everything and nothing attends to it. Its output feeds the head.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from common.conventions import ACTION_DIM

from .encoders import EncoderConfig, lang_encoder, proprio_encoder
from .heads import HEADS
from .projector import Projector, ProjectorConfig
from .trunk import GPTTrunk, TrunkConfig


@dataclass
class PolicyConfig:
    name: str = "geoaware"
    head: str = "mlp"
    chunk: int = 10
    action_dim: int = ACTION_DIM
    num_views: int = 2
    projector: ProjectorConfig = field(default_factory=ProjectorConfig)
    encoders: EncoderConfig = field(default_factory=EncoderConfig)
    trunk: TrunkConfig = field(default_factory=TrunkConfig)
    head_hidden: int = 256
    head_options: dict = field(default_factory=dict)   # extra fields of the head's config (e.g. VQ-BeT's)
    state_dim: int = 0       # POLICY=state only: width of the privileged object state
    state_pos_offsets: list = field(default_factory=list)  # POLICY=state: where free objects' xyz start in it
    state_fine_scale: float = 0.0   # POLICY=state: > 0 adds tanh(offset to the hand / scale) (0: checkpoints before it)
    baku: dict = field(default_factory=dict)   # POLICY=baku / evo0: fields of policy.baku.BakuConfig

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        d = dict(d)
        return cls(projector=ProjectorConfig(**d.pop("projector")), encoders=EncoderConfig(**d.pop("encoders")),
                   trunk=TrunkConfig(**d.pop("trunk")), **d)


class GeoAwarePolicy(nn.Module):
    # The batch entries this policy observes besides "lang" and "proprio"; a checkpoint's policy tells the
    # trainer which store arrays to read and the rollout policy what to compute live (tokens: the backbone).
    obs_keys: tuple[str, ...] = ("tokens",)

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        if cfg.head not in HEADS:
            raise ValueError(f"unknown head {cfg.head!r}; valid: {', '.join(HEADS)}")
        if cfg.projector.d_repr != cfg.encoders.d_repr or cfg.trunk.d_in != cfg.encoders.d_repr:
            raise ValueError("projector, encoders and trunk input must share d_repr")
        self.cfg = cfg
        self.build_observation_encoder(cfg)
        self.lang = lang_encoder(cfg.encoders)
        self.proprio = proprio_encoder(cfg.encoders)
        self.action_token = nn.Parameter(torch.zeros(1, 1, cfg.encoders.d_repr))
        nn.init.normal_(self.action_token, std=0.02)
        self.trunk = GPTTrunk(cfg.trunk)
        head_cfg_cls, head_cls = HEADS[cfg.head]
        self.head = head_cls(head_cfg_cls(d_in=cfg.trunk.width, hidden=cfg.head_hidden, chunk=cfg.chunk,
                                          action_dim=cfg.action_dim, **cfg.head_options))
        # proprio normalisation (z-score), statistics of the training split; saved with the weights
        self.register_buffer("proprio_mean", torch.zeros(cfg.encoders.proprio_dim))
        self.register_buffer("proprio_std", torch.ones(cfg.encoders.proprio_dim))

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        self.projector = Projector(cfg.projector, cfg.num_views)

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Backbone tokens obs["tokens"] [B, V, L, P, C] -> one trunk token per view [B, V, D_repr]."""
        return self.projector(obs["tokens"])

    def set_normalization(self, proprio_mean, proprio_std, **extra) -> None:
        self.proprio_mean.copy_(torch.as_tensor(proprio_mean, dtype=torch.float32))
        self.proprio_std.copy_(torch.as_tensor(proprio_std, dtype=torch.float32).clamp(min=1e-6))

    def sequence(self, batch: dict) -> torch.Tensor:
        """[B, 2 + n_obs + 1, D_repr] trunk input: [lang, obs tokens (one per view), proprio, ACTION]."""
        lang, proprio = batch["lang"], batch["proprio"]
        B = proprio.shape[0]
        views = self.observation({k: batch[k] for k in self.obs_keys}, lang, proprio)   # [B, n_obs, D]
        p = self.proprio((proprio - self.proprio_mean) / self.proprio_std)
        return torch.cat([self.lang(lang)[:, None], views, p[:, None], self.action_token.expand(B, 1, -1)], dim=1)

    def encode(self, batch: dict) -> torch.Tensor:
        return self.trunk(self.sequence(batch))[:, -1]                      # ACTION output [B, width]

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        return self.head.loss(self.encode(batch), batch["actions"], batch["mask"])

    @torch.no_grad()
    def predict(self, batch: dict) -> torch.Tensor:
        """Action chunk [B, K, 7] from a batch holding `obs_keys`, "lang" [B, 384] and "proprio" [B, 8]."""
        return self.head.predict(self.encode(batch))


class StatePolicy(GeoAwarePolicy):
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


class BlindPolicy(GeoAwarePolicy):
    """CONTROL: the same language, proprio, trunk and head with no observation token at all. What it
    achieves is what a task allows without seeing; a vision policy earns its images only by beating it
    on the same episodes (pipeline/stats.py: paired interval above 0)."""

    obs_keys = ()

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        pass

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return proprio.new_zeros(len(proprio), 0, self.cfg.encoders.d_repr)              # [B, 0, D]
