"""VQ-BeT action head ("GeoAware VQ-BeT"): a residual VQ-VAE turns each action chunk into a few
discrete codes; the policy classifies the codes and regresses a small continuous offset.

Design and settings (docs/policy.md, "VQ-BeT head"; jayLEE0301/vq_bet_official and BAKU's copy of it,
agent/networks/policy_head.py + utils/vqbet/):
- VQ-VAE over the flattened chunk (K x 7 = 70): MLP encoder 70 -> 128 -> 128 -> latent 256 (BAKU; the
  original uses 512), ReLU, orthogonal init; `ResidualVQ` of `vector-quantize-pytorch` with 2 residual
  codebooks ("groups") of 16 codes, EMA updates with decay 0.8, no k-means init, no dead-code
  replacement, straight-through gradients (the reference's behaviour; the library's newer default,
  the rotation trick, is switched off); MLP decoder latent -> 128 -> 128 -> 70.
  Stage-1 loss = L1(reconstruction) + 5 x commitment (sum over the codebooks).
- Stage 1 trains the VQ-VAE alone on the training chunks (`vqvae_loss`), then `freeze_vqvae()`.
- Stage 2 (`loss`), from the trunk feature h: primary code logits = MLP h -> hidden -> hidden -> 16;
  secondary code logits = MLP [h, one-hot(primary)] -> hidden -> 16 (sequential selection; trained on
  the true primary code); offsets = MLP h -> hidden -> hidden -> 2 x 16 x 70, one chunk-sized offset
  per (codebook, code). Loss = 5 x focal(primary) + 0.5 x focal(secondary) + 100 (BAKU) x
  L1(decode(true codes) + offsets of the true codes, true chunk), focal gamma 2. The targets are the
  codes the frozen VQ-VAE assigns to the true chunk; the decoded chunk carries no gradient.
  (The references add the offsets of the *sampled* codes in the L1 term; here the true codes are
  used, so the offset regression does not depend on the classifier's current guess.)
- `predict`: codes by argmax (default) or sampled at `temperature` (`sample=True`), decode, add the
  selected offsets, clip to [-1, 1] (LIBERO's action range).

Padding: targets are zero-padded past an episode's end (mask False). Before a chunk is encoded its
padded steps are replaced by the row's last valid action ("hold the final action"), so a chunk that
ends an episode gets the code of a robot that stops there, not of a jump to the all-zero action;
every chunk is encoded this way (stage 1 and the stage-2 targets). The stage-2 L1 term is masked.

Codebook buffers (EMA) and the `vq_trained` flag are in the state_dict. Under DDP the library
all-reduces the EMA statistics (it decides when the head is built: `torch.distributed` initialised),
so every rank must run the stage-1 forward.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from common.conventions import ACTION_DIM


@dataclass
class VQBeTHeadConfig:
    d_in: int = 256              # trunk width (set by TrunkPolicy)
    hidden: int = 256            # code/offset MLP width (set by TrunkPolicy)
    chunk: int = 10              # K
    action_dim: int = ACTION_DIM
    n_codebooks: int = 2         # residual VQ depth ("groups")
    codebook_size: int = 16
    latent: int = 256            # VQ-VAE latent (BAKU 256; original 512)
    vq_hidden: int = 128         # VQ-VAE encoder/decoder MLP width (reference EncoderMLP hidden_dim)
    commit_weight: float = 5.0
    ema_decay: float = 0.8
    primary_weight: float = 5.0
    secondary_weight: float = 0.5
    offset_weight: float = 100.0  # BAKU (the original uses 1000)
    focal_gamma: float = 2.0
    sample: bool = False         # predict: sample the codes (else argmax)
    temperature: float = 1.0     # softmax temperature when sampling


def _mlp(d_in: int, hidden: list[int], d_out: int) -> nn.Sequential:
    """Linear + ReLU per hidden layer, linear output."""
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(d_in, h), nn.ReLU()]
        d_in = h
    layers.append(nn.Linear(d_in, d_out))
    return nn.Sequential(*layers)


def _orthogonal_init(m: nn.Module) -> None:  # the reference VQ-VAE's weights_init_encoder
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        nn.init.zeros_(m.bias)


def hold_last_valid(chunks: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B, K, A] chunks with the steps where mask is False replaced by the last valid action before
    them (the final action is held past the episode end). A row without any valid step is left as is."""
    K = chunks.shape[1]
    pos = torch.arange(K, device=chunks.device).expand_as(mask)
    last = torch.where(mask, pos, torch.full_like(pos, -1)).cummax(dim=1).values   # last valid index <= t
    src = torch.where(last >= 0, last, pos)
    return chunks.gather(1, src[..., None].expand_as(chunks))


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Mean of -(1 - p_t)^gamma log p_t (miniBET / VQ-BeT FocalLoss)."""
    logp = F.log_softmax(logits, dim=-1).gather(-1, target[:, None]).squeeze(-1)
    return (-(1 - logp.exp()) ** gamma * logp).mean()


class ResidualVQVAE(nn.Module):
    """Flattened chunk [B, K*A] <-> latent [B, latent] <-> residual codes [B, n_codebooks]."""

    def __init__(self, cfg: VQBeTHeadConfig):
        super().__init__()
        # imported here: vector-quantize-pytorch (with einx, sympy) adds ~1 s to every process that
        # imports policy.heads; only VQ-BeT runs pay it
        from vector_quantize_pytorch import ResidualVQ
        io = cfg.chunk * cfg.action_dim
        self.encoder = _mlp(io, [cfg.vq_hidden, cfg.vq_hidden], cfg.latent)
        self.decoder = _mlp(cfg.latent, [cfg.vq_hidden, cfg.vq_hidden], io)
        self.encoder.apply(_orthogonal_init)
        self.decoder.apply(_orthogonal_init)
        self.rvq = ResidualVQ(dim=cfg.latent, num_quantizers=cfg.n_codebooks, codebook_size=cfg.codebook_size,
                              decay=cfg.ema_decay, kmeans_init=False, rotation_trick=False)

    def quantize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x [B, K*A] -> (quantised latent [B, latent], codes [B, G] long, commitment loss summed over
        the codebooks; 0 in eval mode). EMA codebook updates happen here in train mode."""
        z = self.encoder(x)[:, None]                               # ResidualVQ wants [B, N, D]
        q, codes, commit = self.rvq(z)
        return q[:, 0], codes[:, 0], commit.sum()

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """codes [B, G] -> decoded flat chunk [B, K*A]."""
        return self.decoder(self.rvq.get_output_from_indices(codes[:, None])[:, 0])


class VQBeTHead(nn.Module):
    needs_stage1 = True  # the trainer fits the VQ-VAE (vqvae_loss) and calls freeze_vqvae() first

    def __init__(self, cfg: VQBeTHeadConfig):
        super().__init__()
        if cfg.n_codebooks < 1 or cfg.codebook_size < 2:
            raise ValueError(f"VQ-BeT needs n_codebooks >= 1 and codebook_size >= 2, got {cfg.n_codebooks}, "
                             f"{cfg.codebook_size}")
        if cfg.temperature <= 0:
            raise ValueError(f"VQ-BeT sampling temperature must be > 0, got {cfg.temperature}")
        self.cfg = cfg
        G, C, KA = cfg.n_codebooks, cfg.codebook_size, cfg.chunk * cfg.action_dim
        self.vqvae = ResidualVQVAE(cfg)
        # code g is predicted from [h, one-hot(code 0..g-1)]: the primary from h alone
        self.code_nets = nn.ModuleList(
            [_mlp(cfg.d_in, [cfg.hidden, cfg.hidden], C)]
            + [_mlp(cfg.d_in + g * C, [cfg.hidden], C) for g in range(1, G)])
        self.offset_net = _mlp(cfg.d_in, [cfg.hidden, cfg.hidden], G * C * KA)
        self.register_buffer("vq_trained", torch.tensor(False))   # persistent: saved with the weights

    # ---- stage 1: the VQ-VAE -------------------------------------------------------------------
    def vqvae_parameters(self) -> Iterator[nn.Parameter]:
        return (p for p in self.vqvae.parameters() if p.requires_grad)

    def _flat(self, chunks: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return hold_last_valid(chunks, mask.bool()).reshape(chunks.shape[0], -1)

    def vqvae_loss(self, chunks: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Stage-1 loss on [B, K, A] chunks (padded steps held, see module doc): L1 reconstruction +
        commit_weight x commitment. In train mode the EMA codebooks update in this forward; in eval
        mode (or once frozen) nothing changes and the commitment term is 0: use that for validation."""
        x = self._flat(chunks, mask)
        q, codes, commit = self.vqvae.quantize(x)
        recon = (self.vqvae.decoder(q) - x).abs().mean()
        loss = recon + self.cfg.commit_weight * commit
        return loss, {"recon_l1": recon.detach(), "commit": commit.detach(),
                      "codes_used": torch.tensor(float(codes[:, 0].unique().numel()))}

    def freeze_vqvae(self) -> None:
        """End of stage 1: VQ-VAE weights stop training and the codebooks stop their EMA updates."""
        for p in self.vqvae.parameters():
            p.requires_grad_(False)
            p.grad = None      # an optimiser that still holds these parameters skips them (no decay either)
        self.vqvae.eval()
        self.vq_trained.fill_(True)

    def train(self, mode: bool = True) -> "VQBeTHead":
        super().train(mode)
        if bool(self.vq_trained):
            self.vqvae.eval()  # a frozen VQ-VAE stays in eval mode (no EMA updates) in policy.train()
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        if bool(self.vq_trained):       # a checkpoint of a trained head loads frozen
            self.freeze_vqvae()

    @torch.no_grad()
    def encode(self, chunks: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Codes [B, G] of [B, K, A] chunks under the current VQ-VAE (no codebook update)."""
        was = self.vqvae.training
        self.vqvae.eval()
        codes = self.vqvae.quantize(self._flat(chunks, mask))[1]
        self.vqvae.train(was)
        return codes

    # ---- stage 2: code classification + offsets --------------------------------------------------
    def _code_logits(self, h: torch.Tensor, g: int, prev: torch.Tensor) -> torch.Tensor:
        """Logits of code g given the codes of codebooks < g ([B, g] long)."""
        C = self.cfg.codebook_size
        x = torch.cat([h, F.one_hot(prev, C).flatten(1).to(h.dtype)], dim=-1) if g else h
        return self.code_nets[g](x)

    def _chunk(self, h: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """Decoded chunk of `codes` [B, G] plus their offsets -> [B, K, A] (decoded part gradient-free)."""
        cfg, B = self.cfg, h.shape[0]
        with torch.no_grad():
            decoded = self.vqvae.decode_codes(codes)
        offsets = self.offset_net(h).view(B, cfg.n_codebooks, cfg.codebook_size, -1)
        picked = offsets.gather(2, codes[:, :, None, None].expand(-1, -1, 1, offsets.shape[-1]))
        return (decoded + picked.sum(dim=(1, 2))).view(B, cfg.chunk, cfg.action_dim)

    def _require_trained(self) -> None:
        if not bool(self.vq_trained):
            raise RuntimeError("VQ-BeT head: the VQ-VAE is not trained; run stage 1 (vqvae_loss) and "
                               "freeze_vqvae() before the policy loss or predict")

    def loss(self, h: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Stage-2 loss (see module doc); padded chunk positions (mask False) contribute nothing."""
        self._require_trained()
        cfg = self.cfg
        codes = self.encode(target, mask)                                       # [B, G]
        logits = [self._code_logits(h, g, codes[:, :g]) for g in range(cfg.n_codebooks)]
        focal = [focal_loss(lg, codes[:, g], cfg.focal_gamma) for g, lg in enumerate(logits)]
        focal_secondary = torch.stack(focal[1:]).sum() if len(focal) > 1 else h.new_zeros(())
        err = (self._chunk(h, codes) - target).abs().mean(-1)                   # [B, K]
        m = mask.to(err.dtype)
        offset_l1 = (err * m).sum() / m.sum().clamp(min=1.0)
        loss = cfg.primary_weight * focal[0] + cfg.secondary_weight * focal_secondary + cfg.offset_weight * offset_l1
        acc = (logits[0].argmax(-1) == codes[:, 0]).float().mean()
        return loss, {"focal_primary": focal[0].detach(), "focal_secondary": focal_secondary.detach(),
                      "offset_l1": offset_l1.detach(), "code_acc_primary": acc}

    @torch.no_grad()
    def predict(self, h: torch.Tensor) -> torch.Tensor:
        """Action chunk [B, K, A]: codes one codebook after the other (argmax, or sampled when
        cfg.sample), decoded + their offsets, clipped to [-1, 1]."""
        self._require_trained()
        cfg = self.cfg
        codes = torch.zeros(h.shape[0], 0, dtype=torch.long, device=h.device)
        for g in range(cfg.n_codebooks):
            logits = self._code_logits(h, g, codes)
            if cfg.sample:
                pick = torch.multinomial(F.softmax(logits / cfg.temperature, dim=-1), 1)
            else:
                pick = logits.argmax(-1, keepdim=True)
            codes = torch.cat([codes, pick], dim=1)
        return self._chunk(h, codes).clamp(-1.0, 1.0)
