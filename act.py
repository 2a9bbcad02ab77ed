"""ACT, Action Chunking with Transformers (Zhao et al. 2023): the paper's fourth baseline of Table I,
as `--variant act`, trained and evaluated by the same `train` / `eval` / `bench` as the VLA family.

    action chunk a [B, H, A], state s ─> CVAE encoder ─> μ, log σ² ─> z ~ N(μ, σ²)   (training only)
    images ─> VisionEncoder ─> image tokens ┐
    [z; s; instruction] ─> three tokens ────┴─> Transformer encoder ─> memory
    H learned queries, memory ─> Transformer decoder ─> â [B, H, A]
    loss = L1(â, a) + β · KL(N(μ, σ²) ‖ N(0, I))                        (ACT's Eq. in Sec. IV)
    rollout: z = 0 (the prior's mean), a query every step, temporal ensembling with weights exp(−0.01 i)

Deviations from the published ACT, each for the same reason as the VLA family's (a CPU, no downloads):
- The image encoder is the VLA family's tiny conv-stem ViT (`foretac.VisionEncoder`, trained from
  scratch) instead of an ImageNet ResNet18; its tokens carry learned view and position embeddings
  instead of ACT's fixed 2-D sine embeddings.
- ACT is single-task; trained here on four tasks, it also gets the instruction as one token (the
  mean of its hashed word embeddings), so that it can tell the tasks apart as the others can.
- No tactile input, as in the paper. Actions and state are normalized as for every variant
  (`data.Normalizer`, delta joint targets with `model.delta_actions`), so all see the same targets.
- Sizes come from `ModelConfig`: `width` and `n_heads` everywhere, `vl_layers` blocks in the CVAE
  encoder and in the encoder, `expert_layers` decoder blocks; `act_latent` and `act_kl_weight` are
  ACT's own (its defaults: 32 and 10).

Rollout settings are not part of the network: `config.variant_overrides("act")` gives ACT's
(`eval.replan=1`, `eval.ensemble=0.01`, since 2026-12-20 also every variant's default, kept here so that
ACT rolls out as ACT whatever the default), which `cli.py train` and `bench` apply unless overridden;
`evaluate.Policy` implements the ensembling. Shape letters are those of foretac.py's glossary, plus
Z the latent size.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from config import Config, ModelConfig
from foretac import MLP, Attention, Block, PolicyModule, Tokenizer, VisionEncoder, random_shift


class DecoderBlock(nn.Module):
    """DETR's decoder layer, pre-norm: self-attention over the queries, cross-attention to the memory, MLP."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: int):
        super().__init__()
        self.n1, self.n2, self.n_mem, self.n3 = (nn.LayerNorm(dim) for _ in range(4))
        self.self_attn, self.cross_attn = Attention(dim, n_heads), Attention(dim, n_heads)
        self.mlp = MLP(dim, mlp_ratio * dim)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        x = x + self.self_attn(self.n1(x))  # [B, H, D]
        x = x + self.cross_attn(self.n2(x), ctx=self.n_mem(memory))
        return x + self.mlp(self.n3(x))


def kl_to_standard_normal(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(μ, σ²) ‖ N(0, I)) summed over the latent dims, averaged over the batch (ACT's `kl_divergence`).

    mu, logvar [B, Z] -> scalar; zero exactly when μ = 0 and log σ² = 0.
    """
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()


class ACT(PolicyModule):
    """The CVAE policy of ACT; `loss(batch, progress)` and `sample_with_forecast(obs)` as ForeTacVLA has them."""

    def __init__(self, cfg: Config | ModelConfig):
        super().__init__()
        cfg = cfg.model if isinstance(cfg, Config) else cfg
        if cfg.variant != "act":
            raise ValueError(f"ACT builds variant 'act', got {cfg.variant!r}")
        self.cfg = cfg
        D, Z, H = cfg.width, cfg.act_latent, cfg.horizon
        # --- CVAE encoder q(z | a, s): [CLS; s; a_1..a_H] -> μ, log σ² from the CLS token ---
        self.cvae_cls = nn.Parameter(0.02 * torch.randn(1, 1, D))
        self.cvae_state = nn.Linear(cfg.state_dim, D)
        self.cvae_action = nn.Linear(cfg.action_dim, D)
        self.cvae_pos = nn.Parameter(0.02 * torch.randn(1, 2 + H, D))
        self.cvae_blocks = nn.ModuleList(Block(D, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.vl_layers))
        self.cvae_norm = nn.LayerNorm(D)
        self.to_latent = nn.Linear(D, 2 * Z)
        # --- the policy p(a | z, observation) ---
        self.vision = VisionEncoder(cfg)
        self.tokenizer = Tokenizer(cfg.vocab_size, cfg.max_text_tokens)
        self.text_emb = nn.Embedding(cfg.vocab_size, D)
        self.latent_in = nn.Linear(Z, D)
        self.state_in = nn.Linear(cfg.state_dim, D)
        self.token_pos = nn.Parameter(0.02 * torch.randn(1, 3, D))  # latent, state, instruction
        self.enc_blocks = nn.ModuleList(Block(D, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.vl_layers))
        self.enc_norm = nn.LayerNorm(D)
        self.queries = nn.Parameter(0.02 * torch.randn(1, H, D))
        self.dec_blocks = nn.ModuleList(DecoderBlock(D, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.expert_layers))
        self.dec_norm = nn.LayerNorm(D)
        self.action_out = nn.Linear(D, cfg.action_dim)

    def _check_obs(self, obs: dict) -> None:
        c = self.cfg
        want = (c.n_cams, 3, c.image_size, c.image_size)
        if obs["images"].dtype != torch.uint8 or tuple(obs["images"].shape[1:]) != want:
            raise ValueError(f"obs['images'] must be uint8 [B, {', '.join(map(str, want))}], got "
                             f"{obs['images'].dtype} {list(obs['images'].shape)}")
        if tuple(obs["state"].shape[1:]) != (c.state_dim,):
            raise ValueError(f"obs['state'] must be [B, {c.state_dim}], got {list(obs['state'].shape)}")

    def posterior(self, actions: torch.Tensor, actions_mask: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | a, s): actions [B, H, A] (normalized), mask [B, H] (False past the episode end), state [B, S]
        -> μ [B, Z], log σ² [B, Z]. Padded steps are masked out of the attention, as ACT's `is_pad`."""
        B = actions.shape[0]
        x = torch.cat([self.cvae_cls.expand(B, -1, -1), self.cvae_state(state)[:, None],
                       self.cvae_action(actions)], 1) + self.cvae_pos  # [B, 2 + H, D]
        keys = torch.cat([torch.ones(B, 2, dtype=torch.bool, device=x.device), actions_mask.bool()], 1)  # [B, 2 + H]
        for blk in self.cvae_blocks:
            x = blk(x, keys)
        return self.to_latent(self.cvae_norm(x[:, 0])).chunk(2, dim=-1)  # 2 × [B, Z]

    def decode(self, obs: dict, z: torch.Tensor) -> torch.Tensor:
        """p(a | z, images, state, instruction): z [B, Z] -> the chunk â [B, H, A] (normalized)."""
        self._check_obs(obs)
        state = obs["state"].float()  # [B, S]
        B = state.shape[0]
        z_vis = self.vision(obs["images"])  # [B, V·P, D]
        ids, text_mask = self.tokenizer(obs["instruction"], state.device)  # [B, Lt]
        w = text_mask.float()[..., None]  # [B, Lt, 1]
        z_text = (self.text_emb(ids) * w).sum(1) / w.sum(1).clamp(min=1.0)  # [B, D], mean word embedding
        tokens = torch.stack([self.latent_in(z), self.state_in(state), z_text], 1) + self.token_pos  # [B, 3, D]
        memory = torch.cat([tokens, z_vis], 1)  # [B, 3 + V·P, D]
        for blk in self.enc_blocks:
            memory = blk(memory)
        memory = self.enc_norm(memory)
        x = self.queries.expand(B, -1, -1)  # [B, H, D]
        for blk in self.dec_blocks:
            x = blk(x, memory)
        return self.action_out(self.dec_norm(x))  # [B, H, A]

    def loss(self, batch: dict, progress: float, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """L1 on the chunk (masked past the episode end) + act_kl_weight · KL; `progress` is unused (no curriculum)."""
        c = self.cfg
        actions = batch["actions"].float()  # [B, H, A]
        mask = batch["actions_mask"].to(actions.device)  # [B, H]
        mu, logvar = self.posterior(actions, mask, batch["state"].float())  # [B, Z] each
        eps = torch.randn(mu.shape, device=mu.device, generator=generator)
        z = mu + (0.5 * logvar).exp() * eps  # reparameterization
        if self.training and c.image_shift > 0:
            batch = {**batch, "images": random_shift(batch["images"], c.image_shift, generator)}
        pred = self.decode(batch, z)  # [B, H, A]
        w = mask.float()
        l1 = ((pred - actions).abs().mean(-1) * w).sum() / w.sum().clamp(min=1.0)
        kl = kl_to_standard_normal(mu, logvar)
        loss = l1 + c.act_kl_weight * kl
        return loss, {"action_loss": float(l1.detach()), "kl": float(kl.detach()), "forecast_loss": 0.0,
                      "loss": float(loss.detach()), "gt_future": 0.0}

    @torch.no_grad()
    def sample_with_forecast(self, obs: dict, generator: torch.Generator | None = None) -> tuple[torch.Tensor, None]:
        """The chunk at the prior's mean z = 0 (deterministic; `generator` is unused) -> ([B, H, A], None)."""
        B = obs["state"].shape[0]
        z = torch.zeros(B, self.cfg.act_latent, device=obs["state"].device)
        return self.decode(obs, z), None
