"""The trunk every policy here shares (BAKU's design): [lang, observation tokens, proprio, ACTION] -> GPT
trunk -> action head, and the one policy config. GeoAware, the BAKU baselines and the controls are
siblings that extend `TrunkPolicy`, each with its own observation encoder.

`PolicyConfig` holds every setting as a typed config: the projector's, encoders', trunk's, the head's own
(`head_config`: MLPHeadConfig or VQBeTHeadConfig, by `head`) and, for POLICY=baku / evo0, the BAKU image
encoder's (`baku`: BakuConfig, None for the other policies). `to_dict` / `from_dict` are the checkpoint's
`policy_config` (and save_pretrained's config.json); `from_dict` also reads those written before the typed
configs (`head_options: {...}`, the head's options, and `baku: {...}`, BakuConfig's fields, `{}` for none).

Token order into the trunk: [lang, observations (one per view), proprio, ACTION]; with the causal mask the
ACTION token (last) attends to everything and nothing attends to it. Its output feeds the head.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
from torch import nn

from common.conventions import ACTION_DIM

from .configs import BAKU_POLICIES, BakuConfig
from .encoders import EncoderConfig, lang_encoder, proprio_encoder
from .heads import HEADS, HeadConfig, head_config_options, make_head_config
from .projector import ProjectorConfig
from .trunk import GPTTrunk, TrunkConfig

# "default": PyTorch's init, GPT-2's for the trunk's positions, the ACTION token N(0, 0.02).
# "orthogonal": upstream BAKU's (`utils.weight_init`, applied to the GPT, the action head and the language
# and proprio projectors): every Linear orthogonal with bias 0; the ACTION token N(0, 1) (`torch.randn`).
# The observation encoder keeps its own init either way (BAKU's image encoder keeps PyTorch's).
INITS = ("default", "orthogonal")


def orthogonal_init(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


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
    # the head's own config, HEADS[head][0] (None: its defaults); its HEAD_FIXED fields (d_in, hidden, chunk,
    # action_dim) are not read: TrunkPolicy builds the head with trunk.width, head_hidden, chunk, action_dim
    head_config: HeadConfig | None = None
    state_dim: int = 0       # POLICY=state only: width of the privileged object state
    state_pos_offsets: list = field(default_factory=list)  # POLICY=state: where free objects' xyz start in it
    state_fine_scale: float = 0.0   # POLICY=state: > 0 adds tanh(offset to the hand / scale) (0: checkpoints before it)
    baku: BakuConfig | None = None  # POLICY=baku / evo0 (None: BakuConfig's defaults); None for the other policies
    init: str = "default"    # "orthogonal": upstream BAKU's (INITS)

    def __post_init__(self):
        if self.head_config is None and self.head in HEADS:   # an unknown head: TrunkPolicy says so
            self.head_config = HEADS[self.head][0]()
        if self.baku is None and self.name in BAKU_POLICIES:
            self.baku = BakuConfig()

    def to_dict(self) -> dict:
        """JSON-able; the head config without its HEAD_FIXED fields (set from this config's own)."""
        d = asdict(self)
        if self.head_config is not None:
            d["head_config"] = head_config_options(self.head_config)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        """`to_dict`'s dict, or one written before the typed configs: `head_options` (the head config's
        options, e.g. {"loss": "nll"}) and `baku` ({} for none, else BakuConfig's fields), same model."""
        d = dict(d)
        options = d.pop("head_config", None)
        if options is None:
            options = d.pop("head_options", None) or {}
        head_config = make_head_config(d.get("head", cls.head), options)   # a bad key: one line naming the valid
        baku = d.pop("baku", None)
        return cls(projector=ProjectorConfig(**d.pop("projector")), encoders=EncoderConfig(**d.pop("encoders")),
                   trunk=TrunkConfig(**d.pop("trunk")), head_config=head_config,
                   baku=BakuConfig(**baku) if baku else None, **d)


class TrunkPolicy(nn.Module):
    """What every trunk-based policy shares: language and proprio encoders, a learned ACTION token, the
    GPT trunk and the action head. A policy says what it observes (`obs_keys`) and how its observation
    becomes trunk tokens (`build_observation_encoder`, `observation`): GeoAware (policy/geoaware.py) from
    backbone tokens, BAKU and Evo-0 BAKU (policy/baku.py) from images, the controls (policy/controls.py)
    from privileged state or nothing."""

    # The batch entries this policy observes besides "lang" and "proprio"; a checkpoint's policy tells the
    # trainer which store arrays to read and the rollout policy what to compute live (tokens: the backbone).
    obs_keys: tuple[str, ...] = ()

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        if cfg.head not in HEADS:
            raise ValueError(f"unknown head {cfg.head!r}; valid: {', '.join(HEADS)}")
        if cfg.init not in INITS:
            raise ValueError(f"unknown init {cfg.init!r}; valid: {', '.join(INITS)}")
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
        if not isinstance(cfg.head_config, head_cfg_cls):
            raise ValueError(f"head {cfg.head!r} takes a {head_cfg_cls.__name__}, got head_config "
                             f"{type(cfg.head_config).__name__}")
        # a copy: the head's config may be changed at evaluation (VQ-BeT's sampling) without touching cfg
        self.head = head_cls(replace(cfg.head_config, d_in=cfg.trunk.width, hidden=cfg.head_hidden, chunk=cfg.chunk,
                                     action_dim=cfg.action_dim))
        # proprio normalisation (z-score), statistics of the training split; saved with the weights
        self.register_buffer("proprio_mean", torch.zeros(cfg.encoders.proprio_dim))
        self.register_buffer("proprio_std", torch.ones(cfg.encoders.proprio_dim))
        if cfg.init == "orthogonal":   # after every module is built: the default path's draws are unchanged
            for part in (self.trunk, self.head, self.lang, self.proprio):
                orthogonal_init(part)
            with torch.no_grad():
                self.action_token.normal_(0.0, 1.0)

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        """Build the modules that turn `obs_keys` into trunk tokens (called first: the order of the
        parameters' initialisation is the same in every policy)."""
        raise NotImplementedError

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The observed entries of a batch -> trunk tokens [B, n_obs, D_repr]."""
        raise NotImplementedError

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
