"""ForeTac-VLA: a tactile-vision-language-action policy with bidirectional cross-attention and
multi-step tactile forecasting (paper: ../shared/paper/foretac-vla.tex, Sec. III, Fig. 1).

The blocks come first, the whole model (`ForeTacVLA`) after them, in the order of Fig. 1; LoRA and
checkpoint input/output close the file. The configuration is in config.py (`ModelConfig`).

    images (ext, wrist) ─> VisionEncoder ─┐
    instruction ─> Tokenizer ─> embed     ├─> VLBackbone ─> z_VL           (Eq. 1)
    state ─> one token per dim ───────────┘
    tactile [K, F, 7, 4] ─> TactileEncoder ─> z_Tac
    z_VL, z_Tac ─> BidirectionalFusion ─> z_VL,r  z_Tac,r                  (Eqs. 3-4)
    [z_Tac,r; z_VL,r] ─> TactileForecaster ─> ΔT̂ at +5/+10/+15/+20,
                          T̂ = T_t + ΔT̂                                     (Eqs. 5-7)
    T̂ (or the ground truth early in training) ─> FutureTactileEncoder ─> z_future
    z_prefix = [z_VL,r; z_future]                                          (Eq. 2)
    z_prefix, noisy chunk x_t, time t ─> ActionExpert ─> velocity          (flow matching)

Design choices and deviations from the paper (each repeated where it is implemented):
- The backbone is a *tiny* ViT + hashed word tokenizer trained from scratch, a stand-in for π0.5's
  SigLIP + PaliGemma (~3 B parameters), so that the model trains on a laptop CPU and nothing is
  downloaded. The token layout follows π0.5: image tokens, then language tokens, then one token per
  robot state dimension after the instruction. π0.5 makes that token from 256 bins over [-1, 1]; our
  default makes it linearly from the continuous value (`state_encoding`, see ModelConfig).
- Image tokens come from a conv stem (three stride-2 convolutions) instead of a linear patch
  embedding, and training shifts the images by up to ±2 pixels (`vision_stem`, `image_shift`).
- The action expert cross-attends to the prefix (π0's expert attends to the prefix through a shared
  attention over the concatenated sequence; with a separate small expert, cross-attention is the
  equivalent that lets the prefix's keys/values be computed once per `sample_actions` call).
- Flow matching follows π0/π0.5: t=1 is noise, t=0 is data, x_t = t·ε + (1−t)·a, target velocity
  u = ε − a, t ~ 0.999·Beta(1.5, 1) + 0.001, Euler from t=1 to t=0 in 10 steps; time enters through
  adaptive RMSNorm (scale, shift and a residual gate per sub-layer), as in π0.5.
- The paper does not specify the future tactile encoder; ours encodes each horizon's state and its
  change from the current frame (mirroring the tactile encoder's absolute + change input) into one
  token per horizon, plus a learned horizon embedding.
- After the curriculum switch the action loss back-propagates into the forecaster through the
  predicted states (the paper does not say whether they are detached; we keep the graph whole so
  the forecaster also learns what the policy needs).
- LoRA adapters subclass `nn.Linear`, so base weights keep their names and a checkpoint without
  adapters loads into a model with them.
- With `delta_actions` (default) the six joint targets of a chunk are predicted relative to the current
  joints (openpi's delta actions; the paper does not say), with `delta_gripper` the gripper command
  too, relative to the measured closure or to the command in force (`ModelConfig.delta_dims`,
  `delta_gripper_ref`); `data.to_delta` and
  `data.from_delta` convert (`evaluate.Policy` adds the state back). With `action_frame: tcp` the six
  arm dims are the TCP pose relative to the TCP at t instead, and the rollout solves IK for the
  joint targets (`data.to_tcp_delta` / `from_tcp_delta`).
- The action expert's adaptive norms read the instruction's mean word embedding besides the flow
  time (`expert_conditioning: time+instruction`, default; π0.5's expert reads the time only), so
  each of its layers can switch with the task; trained on four tasks, the time-only expert lost
  the cap task it learns alone (results/).

Tensor axis glossary; the shape comments of every file of the project use these letters:
    B       batch                          T   time steps of an episode
    N       rows of a dataset              V   camera views (2: external, wrist)
    C       colour channels (3)            Hi, Wi  image height, width
    P       patches (image tokens) per view, each p × p pixels; Kp spatial-softmax keypoints per view
    L       token sequence length; named kinds: Lt instruction, Lc tactile tokens, Lk attention keys,
            Lp the whole prefix
    D       model width                    E   action-expert width
    K       tactile history (10)           F   fingers / pads (2: left, right); a pad is 7 rows × 4 columns
    O       forecast offsets (4: +5, +10, +15, +20)
    H       action chunk horizon (20)      A   action dim (7)          S   state dim (7)
So a recorded episode's tactile is [T, F, 7, 4], a model's tactile input [B, K, F, 7, 4], a future
window [B, O, F, 7, 4] and an action chunk [B, H, A]. In formulas T_t, T̂ and ΔT̂ are the paper's
tactile states (Eqs. 5-7), not the time axis.
"""
from __future__ import annotations

import math
import re
import zlib
from pathlib import Path
from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from common import UserError, atomic_path, from_dict, to_dict
from config import Config, ModelConfig

TACTILE_SHAPE = (2, 7, 4)  # F pads × 7 rows (along the finger) × 4 columns (across it), TSF-85
CHECKPOINT_FORMAT = 2  # the layout `save_checkpoint` writes; `read_checkpoint` refuses any other


# =============================================================================================
# Small building blocks
# =============================================================================================
class Attention(nn.Module):
    """Multi-head attention; self-attention when `ctx` is None, cross-attention otherwise.

    `mask` is a bool key mask [B, Lk] (True = attend). `kv` lets a caller pass keys/values computed
    once (`project_kv`) and reuse them, as the action expert does across integration steps.
    """

    def __init__(self, dim: int, n_heads: int, ctx_dim: int | None = None):
        super().__init__()
        ctx_dim = ctx_dim or dim
        self.n_heads = n_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(ctx_dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def project_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, L, _ = ctx.shape
        k, v = self.kv(ctx).view(B, L, 2, self.n_heads, -1).permute(2, 0, 3, 1, 4)  # 2 × [B, heads, L, D/heads]
        return k, v

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        B, L, D = x.shape
        q = self.q(x).view(B, L, self.n_heads, -1).transpose(1, 2)  # [B, heads, L, D/heads]
        k, v = kv if kv is not None else self.project_kv(x if ctx is None else ctx)
        attn_mask = None if mask is None else mask[:, None, None, :]  # [B, 1, 1, Lk]
        if q.device.type == "cpu" and torch.is_autocast_enabled("cpu"):  # bf16 training on a CPU: its bf16
            with torch.autocast("cpu", enabled=False):  # attention backward is ~5x slower than the fp32 one
                y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=attn_mask)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # [B, heads, L, D/heads]
        return self.out(y.transpose(1, 2).reshape(B, L, D))  # [B, L, D]


class MLP(nn.Sequential):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, out or dim))


class Block(nn.Module):
    """Pre-norm transformer block (self-attention + MLP), used by the ViT, the VL backbone and the forecaster."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: int):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, n_heads)
        self.mlp = MLP(dim, mlp_ratio * dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask=mask)
        return x + self.mlp(self.norm2(x))


class CrossBlock(nn.Module):
    """z_q ← z_q + CrossAttn(Q=LN(z_q), K=V=LN(z_kv)), then + MLP: the refinement of Eqs. (3)-(4)."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: int):
        super().__init__()
        self.norm_q, self.norm_kv, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, n_heads)
        self.mlp = MLP(dim, mlp_ratio * dim)

    def forward(self, q: torch.Tensor, kv: torch.Tensor, kv_mask: torch.Tensor | None = None) -> torch.Tensor:
        q = q + self.attn(self.norm_q(q), ctx=self.norm_kv(kv), mask=kv_mask)
        return q + self.mlp(self.norm2(q))


# =============================================================================================
# Vision-language backbone (Eq. 1), a stand-in for π0.5's SigLIP + PaliGemma
# =============================================================================================
class Tokenizer:
    """Hashed word tokenizer: lower-case words -> crc32 buckets in [1, vocab_size); 0 pads.

    Needs no vocabulary file, so nothing is downloaded, and an unknown word simply lands in some
    bucket instead of crashing. crc32 (not Python's salted `hash`) keeps ids equal across processes.
    """

    CACHE = 4096  # texts remembered; a batch repeats a few instructions, so each is split into words once

    def __init__(self, vocab_size: int, max_tokens: int):
        self.vocab_size, self.max_tokens = vocab_size, max_tokens
        self._rows: dict[str, list[int]] = {}  # text -> its Lt ids, zero-padded

    def row(self, text: str) -> list[int]:
        """One text's ids [Lt]: its first Lt words' buckets, then 0s."""
        row = self._rows.get(text)
        if row is None:
            words = re.findall(r"[a-z0-9]+", str(text).lower())[: self.max_tokens]
            row = [1 + zlib.crc32(w.encode()) % (self.vocab_size - 1) for w in words]
            row += [0] * (self.max_tokens - len(row))
            if len(self._rows) < self.CACHE:
                self._rows[text] = row
        return row

    def __call__(self, texts: Sequence[str], device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.tensor([self.row(t) for t in texts], dtype=torch.long).reshape(len(texts), self.max_tokens)
        ids = ids.to(device)
        return ids, ids != 0  # ids [B, Lt], mask [B, Lt]


class VisionEncoder(nn.Module):
    """A tiny ViT shared by the views: patch tokens (linear or conv stem), view + position embeddings, blocks;
    with `vision_keypoints`, one more token per view made from the stem's spatial-softmax keypoints."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.p, self.stem_kind, self.image_norm = cfg.patch_size, cfg.vision_stem, cfg.image_norm
        n_patches = (cfg.image_size // cfg.patch_size) ** 2
        if cfg.vision_stem == "patch":
            self.patch = nn.Linear(3 * cfg.patch_size ** 2, cfg.width)
        else:  # n stride-2 convolutions (/2^n), then one p/2^n × p/2^n convolution per patch -> a token
            chans = (3, *cfg.stem_channels)
            layers: list[nn.Module] = []
            for cin, cout in zip(chans[:-1], chans[1:]):
                layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GELU(approximate="tanh")]
            k = cfg.patch_size // 2 ** len(cfg.stem_channels)
            self.stem = nn.Sequential(*layers, nn.Conv2d(chans[-1], cfg.width, k, stride=k))
        self.pos = nn.Parameter(0.02 * torch.randn(1, n_patches, cfg.width))
        self.n_kp = cfg.vision_keypoints
        if self.n_kp:  # read after min(2, n) convolutions: the stem layer of index kp_at takes that map in
            m = min(2, len(cfg.stem_channels))
            self.kp_at = 2 * m
            self.kp_conv = nn.Conv2d(cfg.stem_channels[m - 1], self.n_kp, 1)  # one heat map per keypoint
            self.kp_log_beta = nn.Parameter(torch.tensor(math.log(10.0)))  # log inverse temperature: a
            #   freshly initialized head's maps vary by tenths, so β = 1 would start every keypoint near the centre
            self.kp_proj = nn.Linear(2 * self.n_kp, cfg.width)
            self.kp_pos = nn.Parameter(0.02 * torch.randn(1, 1, cfg.width))
        self.view = nn.Parameter(0.02 * torch.randn(cfg.n_cams, 1, cfg.width))
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.vit_layers))
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        B, V, C, Hi, Wi = images.shape
        p = self.p
        x = normalize_images(images, self.image_norm)  # [B, V, C, Hi, Wi]
        if self.stem_kind == "patch":
            x = x.view(B * V, C, Hi // p, p, Wi // p, p).permute(0, 2, 4, 1, 3, 5)  # [B·V, Hi/p, Wi/p, C, p, p]
            x = self.patch(x.reshape(B * V, -1, C * p * p))  # [B·V, P, D]
            x = x + self.pos
        else:
            x = x.view(B * V, C, Hi, Wi)
            for i, layer in enumerate(self.stem):
                if self.n_kp and i == self.kp_at:
                    uv = spatial_softmax(self.kp_conv(x), self.kp_log_beta)  # [B·V, Kp, 2]
                x = layer(x)
            x = x.flatten(2).transpose(1, 2) + self.pos  # [B·V, P, D]
            if self.n_kp:
                kp = self.kp_proj(uv.flatten(1))[:, None] + self.kp_pos  # [B·V, 1, D]
                x = torch.cat([x, kp], dim=1)  # [B·V, P+1, D]
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x).view(B, V, -1, x.shape[-1]) + self.view  # [B, V, P(+1), D]
        return x.flatten(1, 2)  # [B, V·P(+1), D]


def normalize_images(images: torch.Tensor, mode: str) -> torch.Tensor:
    """uint8 [B, V, C, Hi, Wi] -> float [B, V, C, Hi, Wi], the encoder's input (`model.image_norm`).

    "fixed": 0..255 -> [-1, 1]. "per_image": each view minus its mean over (C, Hi, Wi), divided by its
    standard deviation there plus one grey level (a uniform view stays zero instead of amplifying its noise).
    The second is nearly blind to a gain: a view g·x enters as x does, but for uint8 rounding and the one
    grey level (at g = 0.3, the `low_light` gain, inputs differ by under 0.1 where they span about ±1.7).
    """
    x = images.float()
    if mode == "fixed":
        return x.div(127.5).sub(1.0)
    mean = x.mean(dim=(2, 3, 4), keepdim=True)  # [B, V, 1, 1, 1]
    std = x.std(dim=(2, 3, 4), keepdim=True)  # [B, V, 1, 1, 1]
    return (x - mean) / (std + 1.0)


def spatial_softmax(heat: torch.Tensor, log_beta: torch.Tensor) -> torch.Tensor:
    """Expected image coordinates of each channel's softmax over its pixels (the spatial softmax of
    Levine et al. 2016, "End-to-end training of deep visuomotor policies"; not part of the paper's model).

    | tensor   | shape            | meaning                                                         |
    |----------|------------------|-----------------------------------------------------------------|
    | heat     | [B·V, Kp, h, w]  | Kp heat maps of each image                                      |
    | log_beta | []               | log inverse temperature: larger -> the softmax nearer an argmax |
    | return   | [B·V, Kp, 2]     | (u, v) in [-1, 1]: u left -> right (columns), v top -> bottom   |

    Pixel centres lie at linspace(-1, 1), so a one-hot map returns its pixel's coordinates exactly and a
    flat map returns (0, 0). Computed in float32 whatever the autocast precision.
    """
    h, w = heat.shape[-2:]
    prob = torch.softmax(heat.float().flatten(2) * log_beta.float().exp(), dim=-1).view(heat.shape)
    cols = torch.linspace(-1.0, 1.0, w, device=heat.device)  # [w]
    rows = torch.linspace(-1.0, 1.0, h, device=heat.device)  # [h]
    u = (prob.sum(2) * cols).sum(-1)  # [B·V, Kp], the column marginal against column coordinates
    v = (prob.sum(3) * rows).sum(-1)  # [B·V, Kp]
    return torch.stack([u, v], dim=-1)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Translate every view of every sample by an integer offset in [-pad, pad]², repeating edge pixels.

    images uint8 [B, V, C, Hi, Wi] -> uint8 [B, V, C, Hi, Wi] (pixel values are moved, never blended).
    Training-only augmentation; clamped indices are replicate padding without the padded copy.
    """
    B, V, C, Hi, Wi = images.shape
    dev = images.device
    off = torch.randint(-pad, pad + 1, (2, B * V), device=dev, generator=generator)  # (dy, dx) per view
    rows = (off[0][:, None] + torch.arange(Hi, device=dev)).clamp(0, Hi - 1)[:, :, None]  # [B·V, Hi, 1]
    cols = (off[1][:, None] + torch.arange(Wi, device=dev)).clamp(0, Wi - 1)[:, None, :]  # [B·V, 1, Wi]
    n = torch.arange(B * V, device=dev)[:, None, None]
    out = images.reshape(B * V, C, Hi, Wi).permute(0, 2, 3, 1)[n, rows, cols]  # [B·V, Hi, Wi, C]
    return out.permute(0, 3, 1, 2).reshape(B, V, C, Hi, Wi)


def _tile(x: torch.Tensor, k: int) -> torch.Tensor:
    """[B, ...] -> [k·B, ...], the batch repeated k times in order (row j·B + b is sample b)."""
    return x.repeat(k, *([1] * (x.dim() - 1)))


class VLBackbone(nn.Module):
    """z_VL = Transformer([z_vis; z_lan+pro]) (Eq. 1): image tokens, instruction tokens, state tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = Tokenizer(cfg.vocab_size, cfg.max_text_tokens)
        self.vision = VisionEncoder(cfg)
        self.text_emb = nn.Embedding(cfg.vocab_size, cfg.width)
        self.text_pos = nn.Parameter(0.02 * torch.randn(1, cfg.max_text_tokens, cfg.width))
        # One token per state dim after the text: π0.5's 256 bins and/or a linear map (`state_encoding`).
        enc = cfg.state_encoding
        self.state_emb = nn.Embedding(cfg.state_bins, cfg.width) if "bins" in enc else None
        if self.state_emb is not None:
            nn.init.normal_(self.state_emb.weight, std=0.02)  # unseen bins start near neutral, not at N(0, 1)
        self.state_pos = nn.Parameter(0.02 * torch.randn(1, cfg.state_dim, cfg.width))  # b_i, the token of dim i
        self.state_lin = nn.Parameter(0.02 * torch.randn(1, cfg.state_dim, cfg.width)) if "linear" in enc else None
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.vl_layers))
        self.norm = nn.LayerNorm(cfg.width)

    def discretize_state(self, state: torch.Tensor) -> torch.Tensor:
        """Normalized state [B, S] in [-1, 1] -> bin ids [B, S] in [0, state_bins)."""
        n = self.cfg.state_bins
        return ((state.clamp(-1, 1) + 1) * 0.5 * n).long().clamp(0, n - 1)

    def forward(self, images: torch.Tensor, instruction: Sequence[str], state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = images.shape[0]
        z_vis = self.vision(images)  # [B, V·P, D]
        ids, text_mask = self.tokenizer(instruction, images.device)  # [B, Lt], [B, Lt]
        z_lan = self.text_emb(ids) + self.text_pos  # [B, Lt, D]
        z_pro = self.state_pos.expand(B, -1, -1)  # [B, S, D]
        if self.state_emb is not None:
            z_pro = z_pro + self.state_emb(self.discretize_state(state))  # π0.5's bins
        if self.state_lin is not None:
            z_pro = z_pro + state.clamp(-1.5, 1.5)[..., None] * self.state_lin  # continuous part
        z = torch.cat([z_vis, z_lan, z_pro], dim=1)  # [B, L, D]
        ones = torch.ones(B, z_vis.shape[1], dtype=torch.bool, device=z.device)
        mask = torch.cat([ones, text_mask, torch.ones(B, z_pro.shape[1], dtype=torch.bool, device=z.device)], 1)  # [B, L]
        for blk in self.blocks:
            z = blk(z, mask)
        return self.norm(z), mask  # z_VL [B, L, D], mask [B, L]

    def instruction_embedding(self, instruction: Sequence[str], device: torch.device) -> torch.Tensor:
        """The instruction's mean word embedding [B, D], before any attention: a task code that no
        image or state changes (what `expert_conditioning: time+instruction` gives the action expert)."""
        ids, mask = self.tokenizer(instruction, device)  # [B, Lt], [B, Lt]
        w = mask.float()[..., None]  # [B, Lt, 1]
        return (self.text_emb(ids) * w).sum(1) / w.sum(1).clamp(min=1.0)  # [B, D]


# =============================================================================================
# Tactile encoder (Sec. III-A)
# =============================================================================================
class TactileEncoder(nn.Module):
    """z_Tac = MLP(flatten([T_{t-K+1..t}; T_{t-K+1..t} − T_{t-K+1}])): absolute history + change from the first frame."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_tokens, self.width = cfg.tactile_tokens, cfg.width
        n_in = 2 * cfg.tactile_history * math.prod(TACTILE_SHAPE)
        self.mlp = nn.Sequential(nn.Linear(n_in, cfg.tactile_hidden), nn.GELU(approximate="tanh"),
                                 nn.Linear(cfg.tactile_hidden, cfg.tactile_tokens * cfg.width))
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, tactile: torch.Tensor) -> torch.Tensor:
        B, K = tactile.shape[:2]
        delta = tactile - tactile[:, :1]  # [B, K, F, 7, 4], change from the first frame of the window
        x = torch.cat([tactile, delta], dim=1).flatten(1)  # [B, 2·K·F·7·4]
        return self.norm(self.mlp(x).view(B, self.n_tokens, self.width))  # z_Tac [B, Lc, D]


# =============================================================================================
# Fusion: bidirectional cross-attention (Eqs. 3-4) and the baselines' fusions
# =============================================================================================
class BidirectionalFusion(nn.Module):
    """Eq. (3): z_Tac,r = CrossAttn(Q=z_Tac, K=V=z_VL);  Eq. (4): z_VL,r = CrossAttn(Q=z_VL, K=V=z_Tac).

    Both directions read the *unrefined* inputs, so they are computed in parallel, as the equations
    are written. `bidirectional=False` keeps only Eq. (4) (the `cross` / `cross_forecast` ablations),
    and z_Tac passes through unchanged.
    """

    def __init__(self, cfg: ModelConfig, bidirectional: bool):
        super().__init__()
        self.vl_from_tac = CrossBlock(cfg.width, cfg.n_heads, cfg.mlp_ratio)  # Eq. (4)
        self.tac_from_vl = CrossBlock(cfg.width, cfg.n_heads, cfg.mlp_ratio) if bidirectional else None  # Eq. (3)

    def forward(self, z_vl: torch.Tensor, vl_mask: torch.Tensor, z_tac: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z_vl_r = self.vl_from_tac(z_vl, z_tac)  # [B, L, D]
        z_tac_r = self.tac_from_vl(z_tac, z_vl, vl_mask) if self.tac_from_vl is not None else z_tac  # [B, Lc, D]
        return z_vl_r, z_tac_r


class FiLMFusion(nn.Module):
    """TacFiLM-style baseline: z_VL ← z_VL ⊙ (1 + γ) + β with (γ, β) = Linear(mean(z_Tac))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.film = nn.Linear(cfg.width, 2 * cfg.width)

    def forward(self, z_vl: torch.Tensor, z_tac: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(z_tac.mean(1, keepdim=True)).chunk(2, dim=-1)  # 2 × [B, 1, D]
        return z_vl * (1 + gamma) + beta  # [B, L, D]


class ContactGate(nn.Module):
    """TacVLA-style baseline: a scalar gate g ∈ (0, 1) from the current contact (per-pad mean, max
    and their change over the window) scales the tactile tokens before they are appended."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4 * TACTILE_SHAPE[0], 32), nn.GELU(approximate="tanh"), nn.Linear(32, 1))

    def forward(self, tactile: torch.Tensor, z_tac: torch.Tensor) -> torch.Tensor:
        now, first = tactile[:, -1].flatten(2), tactile[:, 0].flatten(2)  # [B, F, 7·4] each
        feats = torch.cat([now.mean(-1), now.amax(-1), (now - first).mean(-1), (now - first).abs().amax(-1)], -1)  # [B, 4F]
        g = torch.sigmoid(self.net(feats))  # [B, 1]
        return g[:, :, None] * z_tac  # [B, Lc, D]


# =============================================================================================
# Tactile forecaster (Eqs. 5-7) and future tactile tokens
# =============================================================================================
class TactileForecaster(nn.Module):
    """ΔT̂_{t+O} = F_pred(z_mem), z_mem = [z_Tac,r; z_VL,r] (Eqs. 5-6); T̂_{t+O} = T_t + ΔT̂_{t+O} (Eq. 7).

    A transformer decoder: one learned query per offset; each block lets the queries attend to each
    other, then to the memory, then applies an MLP; each query is read out linearly into a 2×7×4
    change. (A decoder rather than an encoder over [queries; memory]: the memory's ~60 tokens are
    then only projected to keys/values, which keeps training inside the CPU speed budget.)
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        n_off = len(cfg.forecast_offsets)
        self.queries = nn.Parameter(0.02 * torch.randn(1, n_off, cfg.width))
        self.self_blocks = nn.ModuleList(Block(cfg.width, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.forecaster_layers))
        self.cross_blocks = nn.ModuleList(CrossBlock(cfg.width, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.forecaster_layers))
        self.norm = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, math.prod(TACTILE_SHAPE))

    def forward(self, z_tac_r: torch.Tensor, z_vl_r: torch.Tensor, vl_mask: torch.Tensor) -> torch.Tensor:
        B, Lc = z_tac_r.shape[:2]
        n_off = self.queries.shape[1]
        z_mem = torch.cat([z_tac_r, z_vl_r], dim=1)  # Eq. (5): [B, Lc + L, D]
        mem_mask = torch.cat([torch.ones(B, Lc, dtype=torch.bool, device=z_mem.device), vl_mask], 1)  # [B, Lc + L]
        x = self.queries.expand(B, -1, -1)  # [B, O, D]
        for sblk, cblk in zip(self.self_blocks, self.cross_blocks):
            x = cblk(sblk(x), z_mem, mem_mask)  # [B, O, D]
        delta = self.head(self.norm(x))  # Eq. (6): [B, O, F·7·4]
        return delta.view(B, n_off, *TACTILE_SHAPE)  # ΔT̂ [B, O, F, 7, 4]


class FutureTactileEncoder(nn.Module):
    """z_future: one token per horizon from [T̂_{t+o}; T̂_{t+o} − T_t] plus a learned horizon embedding.

    The paper leaves this encoder unspecified; absolute + change mirrors the tactile encoder's input.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.mlp = MLP(2 * math.prod(TACTILE_SHAPE), cfg.tactile_hidden, cfg.width)
        self.offset_emb = nn.Parameter(0.02 * torch.randn(1, len(cfg.forecast_offsets), cfg.width))
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, future: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        B, O = future.shape[:2]
        x = torch.cat([future, future - current[:, None]], dim=2).view(B, O, -1)  # [B, O, 2·F·7·4]
        return self.norm(self.mlp(x) + self.offset_emb)  # z_future [B, O, D]


# =============================================================================================
# Action expert: flow matching conditioned on the prefix, time through adaptive RMSNorm
# =============================================================================================
class AdaRMSNorm(nn.Module):
    """RMSNorm whose scale and shift come from the flow-time conditioning (π0.5's adaptive RMSNorm).

    The block computes every modulation of its three sub-layers in one linear layer (`ExpertBlock.mod`)
    so that `sample_actions` can compute all integration steps' modulations in one batched call.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.norm = nn.RMSNorm(dim, elementwise_affine=False)

    def forward(self, x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        return self.norm(x) * (1 + scale) + shift  # [B, H, E]


class ExpertBlock(nn.Module):
    """Self-attention over the chunk, cross-attention to the prefix, MLP; each behind an AdaRMSNorm
    and a time-dependent residual gate."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        E = cfg.expert_width
        self.n1, self.n2, self.n3 = AdaRMSNorm(E), AdaRMSNorm(E), AdaRMSNorm(E)
        self.mod = nn.Linear(E, 9 * E)  # (scale, shift, gate) for each of the 3 sub-layers
        self.self_attn = Attention(E, cfg.n_heads)
        self.cross_attn = Attention(E, cfg.n_heads, ctx_dim=cfg.width)
        self.mlp = MLP(E, cfg.mlp_ratio * E)

    def forward(self, x: torch.Tensor, mod: torch.Tensor, prefix_kv: tuple[torch.Tensor, torch.Tensor],
                prefix_mask: torch.Tensor) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = mod.chunk(9, dim=-1)  # 9 × [B, 1, E]
        x = x + g1 * self.self_attn(self.n1(x, s1, b1))
        x = x + g2 * self.cross_attn(self.n2(x, s2, b2), mask=prefix_mask, kv=prefix_kv)
        return x + g3 * self.mlp(self.n3(x, s3, b3))  # [B, H, E]


class ActionExpert(nn.Module):
    """v_θ(x_t, t | z_prefix): the velocity of the flow from noise (t=1) to the action chunk (t=0)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        E = cfg.expert_width
        self.action_in = nn.Linear(cfg.action_dim, E)
        self.pos = nn.Parameter(0.02 * torch.randn(1, cfg.horizon, E))
        self.time_mlp = nn.Sequential(nn.Linear(E, E), nn.SiLU(), nn.Linear(E, E))
        # time+instruction: the modulations also read the instruction (DiT's class-label conditioning), so
        # every norm of the expert can switch with the task; zero-initialized, it starts as time-only.
        self.task_in = self.new_task_in(cfg) if cfg.expert_conditioning == "time+instruction" else None
        self.blocks = nn.ModuleList(ExpertBlock(cfg) for _ in range(cfg.expert_layers))
        self.norm = nn.RMSNorm(E)
        self.action_out = nn.Linear(E, cfg.action_dim)

    @staticmethod
    def new_task_in(cfg: ModelConfig) -> nn.Linear:
        """The instruction's layer into the modulations, zero-initialized: D -> E."""
        lin = nn.Linear(cfg.width, cfg.expert_width)
        nn.init.zeros_(lin.weight)
        nn.init.zeros_(lin.bias)
        return lin

    def prefix_kv(self, prefix: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Keys/values of the prefix for every block: computed once, reused at every integration step."""
        return [blk.cross_attn.project_kv(prefix) for blk in self.blocks]

    def modulations(self, t: torch.Tensor, task: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Flow times t [N] (and with `task_in` the instruction embeddings task [N, D]) -> each block's
        AdaRMSNorm modulations [N, 1, 9E] (sinusoidal embedding + MLP).

        `sample_actions` passes its `flow_steps` integration times instead of a batch's: N = flow_steps,
        or flow_steps · B with the instruction (step-major).
        """
        E = self.pos.shape[-1]
        freqs = torch.exp(-math.log(10_000.0) * torch.arange(E // 2, device=t.device) / (E // 2))  # [E/2]
        ang = t[:, None] * 1000.0 * freqs  # [N, E/2]
        cond = self.time_mlp(torch.cat([ang.sin(), ang.cos()], dim=-1))  # [N, E]
        if self.task_in is not None:
            if task is None:
                raise ValueError("expert_conditioning 'time+instruction' needs the instruction embedding (task)")
            cond = cond + self.task_in(task)  # [N, E]
        return [blk.mod(F.silu(cond))[:, None] for blk in self.blocks]  # expert_layers × [N, 1, 9E]

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, kv: list, prefix_mask: torch.Tensor,
                mods: list[torch.Tensor] | None = None, task: torch.Tensor | None = None) -> torch.Tensor:
        """x_t [B, H, A], t [B], task [B, D] or None -> velocity [B, H, A]; `mods` = `modulations(t, task)`
        when precomputed."""
        mods = self.modulations(t, task) if mods is None else mods
        x = self.action_in(x_t) + self.pos  # [B, H, E]
        for blk, blk_kv, mod in zip(self.blocks, kv, mods):
            x = blk(x, mod, blk_kv, prefix_mask)
        return self.action_out(self.norm(x))  # [B, H, A]


# =============================================================================================
# The whole model
# =============================================================================================
class PolicyModule(nn.Module):
    """What training and rollouts ask of a policy network; ForeTacVLA and act.ACT implement it.

    Subclasses define `loss(batch, progress, generator) -> (loss, metrics)` and
    `sample_with_forecast(obs, generator) -> (actions [B, H, A], T̂ or None)`, and hold `cfg` (ModelConfig).
    """

    cfg: ModelConfig

    def forward(self, batch: dict, progress: float, generator: torch.Generator | None = None):
        """The training loss; exists so DistributedDataParallel can wrap the model (it calls forward)."""
        return self.loss(batch, progress, generator)

    @torch.no_grad()
    def sample_actions(self, obs: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """An action chunk [B, H, A] (normalized actions). `generator` must live on the model's device."""
        return self.sample_with_forecast(obs, generator)[0]

    def load_init(self, state: dict[str, torch.Tensor]) -> tuple[list[str], list[str]]:
        """Initialize from another model's weights (e.g. a trained `vla` before adding touch).

        Copies every tensor whose name and shape match; LoRA adapters and modules the source lacks
        keep their fresh initialization. -> (loaded names, names left at initialization).
        The backbone and expert must be wholly taken over: a source tensor there that this model lacks
        (it would be dropped and the rest run without it) or a shape mismatch on a shared name means an
        incompatible config and is a UserError. Source tensors elsewhere (e.g. touch modules) may be left out.
        """
        own = self.state_dict()
        dropped = [k for k in state if k.startswith(("backbone.", "expert.")) and k not in own]
        if dropped:
            hint = next(v for part, v in _DROPPED_HINTS.items() if part in dropped[0])  # "" matches every name
            raise UserError(f"the init checkpoint's '{dropped[0]}' has no place in this model, which would drop it; {hint}")
        bad = reshaped_tensors(own, state)
        if bad:
            raise UserError(f"the init checkpoint does not fit this model (e.g. '{bad[0]}' has shape "
                            f"{list(state[bad[0]].shape)}, expected {list(own[bad[0]].shape)}); use the same backbone sizes (width, stem_channels, layers).")
        loaded = [k for k in own if k in state]
        with torch.no_grad():
            for k in loaded:
                own[k].copy_(state[k])
        return loaded, [k for k in own if k not in state]

    def num_params(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


# What to tell a user whose init checkpoint has backbone or expert tensors this model lacks, by a part of the
# tensor's name; the first part found in it wins.
_DROPPED_HINTS = {
    "task_in": "its action expert reads the instruction (model.expert_conditioning 'time+instruction'); set the same "
               "expert_conditioning.",
    "lora_": "it was trained with LoRA adapters, whose update would be lost; set the same model.lora_rank and "
             "lora_alpha, or initialize from its base model.",
    "": "use the same backbone and expert config (vision_stem, state_encoding, layers).",
}


def build_model(cfg: Config | ModelConfig) -> PolicyModule:
    """The network of `cfg.variant`: `act.ACT` for `act`, `ForeTacVLA` for the VLA family."""
    m = cfg.model if isinstance(cfg, Config) else cfg
    if m.variant == "act":
        import act  # act.py builds on this file's blocks, so it is imported when asked for
        return act.ACT(m)
    return ForeTacVLA(m)


class ForeTacVLA(PolicyModule):
    """The policy of Fig. 1 and every VLA-family baseline of Tables I/II, chosen by `cfg.variant` (ACT is act.py).

    `ForeTacVLA(cfg)` takes the whole `Config` or just its `ModelConfig`; only the model part is used.
    Training: `loss(batch, progress) -> (loss, metrics)`. Rollouts: `sample_actions(obs)`, `forecast(obs)`.
    """

    def __init__(self, cfg: Config | ModelConfig):
        super().__init__()
        cfg = cfg.model if isinstance(cfg, Config) else cfg
        self.cfg = cfg
        self.backbone = VLBackbone(cfg)
        v = cfg.variant
        self.tactile_encoder = TactileEncoder(cfg) if cfg.uses_tactile else None
        self.fusion = BidirectionalFusion(cfg, bidirectional=(v == "foretac")) if v in ("foretac", "cross", "cross_forecast") else None
        self.film = FiLMFusion(cfg) if v == "film" else None
        self.gate = ContactGate(cfg) if v == "gate" else None
        self.forecaster = TactileForecaster(cfg) if cfg.uses_forecast else None
        self.future_encoder = FutureTactileEncoder(cfg) if cfg.uses_forecast else None
        self.expert = ActionExpert(cfg)
        if cfg.lora_rank > 0:
            # Sec. III-D: LoRA on the pretrained parts (backbone, action expert), base weights frozen;
            # the new tactile modules train fully.
            apply_lora(self.backbone, cfg.lora_rank, cfg.lora_alpha)
            apply_lora(self.expert, cfg.lora_rank, cfg.lora_alpha)
            if self.expert.task_in is not None:  # new like the tactile modules (a time-only base lacks it): full
                self.expert.task_in = ActionExpert.new_task_in(cfg)

    # ---- the prefix (Eq. 2) -------------------------------------------------------------------
    def _check_obs(self, obs: dict) -> None:
        c = self.cfg
        img, st = obs["images"], obs["state"]
        want_img = (c.n_cams, 3, c.image_size, c.image_size)
        if img.dtype != torch.uint8 or tuple(img.shape[1:]) != want_img:
            raise ValueError(f"obs['images'] must be uint8 [B, {', '.join(map(str, want_img))}], got {img.dtype} {list(img.shape)}")
        if tuple(st.shape[1:]) != (c.state_dim,):
            raise ValueError(f"obs['state'] must be [B, {c.state_dim}], got {list(st.shape)}")
        if len(obs["instruction"]) != img.shape[0]:
            raise ValueError(f"obs['instruction'] must hold {img.shape[0]} strings, got {len(obs['instruction'])}")
        if c.uses_tactile:
            tac = obs["tactile"]
            if tuple(tac.shape[1:]) != (c.tactile_history, *TACTILE_SHAPE):
                raise ValueError(f"obs['tactile'] must be [B, {c.tactile_history}, 2, 7, 4], got {list(tac.shape)}")

    def _prefix(self, obs: dict, future_gt: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """-> z_prefix [B, Lp, D], prefix mask [B, Lp], ΔT̂ [B, O, F, 7, 4] (None without a forecaster).

        `future_gt` (the ground-truth future tactile states) replaces the forecast in z_future
        during the first part of the curriculum; the forecast is computed either way for its loss.
        """
        self._check_obs(obs)
        v = self.cfg.variant
        z_vl, vl_mask = self.backbone(obs["images"], obs["instruction"], obs["state"].float())  # Eq. (1): [B, L, D]
        if v == "vla":
            return z_vl, vl_mask, None
        tactile = obs["tactile"].float()  # [B, K, F, 7, 4]
        z_tac = self.tactile_encoder(tactile)  # [B, Lc, D]
        B, Lc = z_tac.shape[:2]
        tac_mask = torch.ones(B, Lc, dtype=torch.bool, device=z_tac.device)
        if v == "film":
            return self.film(z_vl, z_tac), vl_mask, None
        if v in ("gate", "concat"):
            z_tac = self.gate(tactile, z_tac) if v == "gate" else z_tac
            return torch.cat([z_vl, z_tac], 1), torch.cat([vl_mask, tac_mask], 1), None
        z_vl_r, z_tac_r = self.fusion(z_vl, vl_mask, z_tac)  # Eqs. (3)-(4)
        if v == "cross":
            return z_vl_r, vl_mask, None
        delta = self.forecaster(z_tac_r, z_vl_r, vl_mask)  # Eqs. (5)-(6): ΔT̂ [B, O, F, 7, 4]
        current = tactile[:, -1]  # T_t [B, F, 7, 4]
        future = future_gt.float() if future_gt is not None else current[:, None] + delta  # Eq. (7): T̂ [B, O, F, 7, 4]
        z_future = self.future_encoder(future, current)  # [B, O, D]
        O = z_future.shape[1]
        prefix = torch.cat([z_vl_r, z_future], 1)  # Eq. (2): [B, L + O, D]
        return prefix, torch.cat([vl_mask, torch.ones(B, O, dtype=torch.bool, device=prefix.device)], 1), delta

    def _task(self, obs: dict, device: torch.device) -> torch.Tensor | None:
        """The action expert's instruction embedding [B, D], or None when it is conditioned on time only."""
        if self.expert.task_in is None:
            return None
        return self.backbone.instruction_embedding(obs["instruction"], device)

    # ---- training door --------------------------------------------------------------------------
    def loss(self, batch: dict, progress: float, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """Flow-matching MSE on the action chunk (masked past the episode end) + weighted ΔT MSE.

        `progress` ∈ [0, 1] is the fraction of training done; before `curriculum_switch` the future
        tactile tokens come from the ground truth, after it from the forecaster (Sec. III-D).
        """
        c = self.cfg
        actions = batch["actions"].float()  # [B, H, A]
        mask = batch["actions_mask"].to(actions.device)  # [B, H]
        B, H, A = actions.shape
        k = c.flow_samples  # draws per observation; N = k·B rows below, draw-major (row j·B + b)
        use_gt = c.uses_forecast and progress < c.curriculum_switch
        # π0 convention: t=1 noise, t=0 data; t = 0.999·Beta(1.5, 1) + 0.001, drawn by inverting the
        # Beta(1.5, 1) CDF t^1.5 so that a local generator drives it.
        u = torch.rand(k * B, device=actions.device, generator=generator)
        t = 0.999 * u.pow(1.0 / 1.5) + 0.001  # [N]
        noise = torch.randn((k * B, H, A), device=actions.device, generator=generator)  # ε [N, H, A]
        if self.training and c.image_shift > 0:  # augmentation, drawn after the flow-matching noise
            batch = {**batch, "images": random_shift(batch["images"], c.image_shift, generator)}
        prefix, prefix_mask, delta = self._prefix(batch, batch["tactile_future"] if use_gt else None)
        task = self._task(batch, prefix.device)  # [B, D] or None
        kv = self.expert.prefix_kv(prefix)  # expert_layers × 2 × [B, heads, L, E/heads]
        if k > 1:  # one prefix, k draws: tile along the batch
            actions, mask, prefix_mask = _tile(actions, k), _tile(mask, k), _tile(prefix_mask, k)  # [N, ...]
            kv = [(_tile(kk, k), _tile(vv, k)) for kk, vv in kv]
            task = None if task is None else _tile(task, k)
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions  # [N, H, A]
        v = self.expert(x_t, t, kv, prefix_mask, task=task)  # [N, H, A]
        err = (v - (noise - actions)).pow(2).mean(-1)  # [N, H]
        w = mask.float()
        action_loss = (err * w).sum() / w.sum().clamp(min=1.0)
        metrics = {"action_loss": float(action_loss.detach())}
        loss = action_loss
        if delta is not None:
            target = batch["tactile_future"].float() - batch["tactile"][:, -1:].float()  # ΔT [B, O, F, 7, 4]
            forecast_loss = (delta - target).pow(2).mean()
            loss = loss + c.forecast_loss_weight * forecast_loss
            metrics["forecast_loss"] = float(forecast_loss.detach())
            metrics["forecast_mae"] = float((delta.detach() - target).abs().mean())
        else:
            metrics["forecast_loss"] = 0.0
        metrics["loss"] = float(loss.detach())
        metrics["gt_future"] = float(use_gt)
        return loss, metrics

    # ---- inference doors (`sample_actions` is PolicyModule's) -----------------------------------
    @torch.no_grad()
    def sample_with_forecast(self, obs: dict, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Integrate the flow from noise (t=1) to an action chunk (t=0) with `flow_steps` Euler steps, and
        forecast, from one prefix pass, as a controller wants them; the prefix and its keys/values are
        computed once and reused at every step.

        -> (actions [B, H, A] normalized, T̂ [B, O, F, 7, 4] or None for variants without a forecaster).
        """
        c = self.cfg
        prefix, prefix_mask, delta = self._prefix(obs)
        kv = self.expert.prefix_kv(prefix)
        B = prefix.shape[0]
        x = torch.randn((B, c.horizon, c.action_dim), device=prefix.device, generator=generator)  # x_1 = ε
        dt = 1.0 / c.flow_steps
        # The integration times are known in advance: every step's modulations in one call.
        times = 1.0 - dt * torch.arange(c.flow_steps, device=prefix.device, dtype=prefix.dtype)  # [flow_steps]
        task = self._task(obs, prefix.device)  # [B, D] or None
        n = 1 if task is None else B  # rows per step: the time alone, or one per sample (step-major)
        mods = self.expert.modulations(times.repeat_interleave(n), None if task is None else
                                       _tile(task, c.flow_steps))  # expert_layers × [flow_steps·n, 1, 9E]
        for i in range(c.flow_steps):
            t = times[i].expand(B)  # [B]
            step = [m[i * n:(i + 1) * n] for m in mods]  # expert_layers × [n, 1, 9E]
            x = x - dt * self.expert(x, t, kv, prefix_mask, step)  # x_{t-dt} = x_t - dt·v
        future = None if delta is None else obs["tactile"][:, -1:].float() + delta  # Eq. (7)
        return x, future  # [B, H, A], [B, O, F, 7, 4]

    @torch.no_grad()
    def forecast(self, obs: dict) -> torch.Tensor:
        """Predicted future tactile states T̂_{t+O} = T_t + ΔT̂ (Eq. 7) -> [B, O, F, 7, 4]."""
        if not self.cfg.uses_forecast:
            raise ValueError(f"variant '{self.cfg.variant}' has no tactile forecaster; only foretac and cross_forecast forecast.")
        _, _, delta = self._prefix(obs)
        return obs["tactile"][:, -1:].float() + delta


# =============================================================================================
# LoRA (Sec. III-D): low-rank adapters on the pretrained parts
# =============================================================================================
class LoRALinear(nn.Linear):
    """nn.Linear with a low-rank adapter: y = W x + b + (α/r)·B A x, with B zero-initialized.

    The base weight keeps the name `weight`, so a checkpoint without adapters loads unchanged, and
    at initialization the output equals the base layer's (B = 0).
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True, rank: int = 8, alpha: float = 16.0):
        super().__init__(in_features, out_features, bias=bias)
        self.rank, self.scale = rank, alpha / rank
        self.lora_A = nn.Parameter(torch.randn(rank, in_features) / math.sqrt(in_features))
        self.lora_B = nn.Parameter(torch.zeros(out_features, rank))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x) + self.scale * F.linear(F.linear(x, self.lora_A), self.lora_B)


def apply_lora(module: nn.Module, rank: int, alpha: float) -> None:
    """Swap every nn.Linear below `module` for a LoRALinear and freeze the base weights (in place)."""
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Linear) and not isinstance(child, LoRALinear):
            lora = LoRALinear(child.in_features, child.out_features, child.bias is not None, rank, alpha)
            lora.to(child.weight.device)
            lora.weight.data.copy_(child.weight.data)
            if child.bias is not None:
                lora.bias.data.copy_(child.bias.data)
            setattr(module, name, lora)
        else:
            apply_lora(child, rank, alpha)
    for name, p in module.named_parameters():
        p.requires_grad = "lora_" in name


# =============================================================================================
# Checkpoints: weights, full config, normalization statistics and the step, loadable weights_only
# =============================================================================================
def save_checkpoint(path: str | Path, model: PolicyModule, cfg: Config, normalizer: dict, step: int,
                    optimizer: dict | None = None, extra: dict | None = None,
                    train_model: PolicyModule | None = None) -> None:
    """Write a self-contained checkpoint atomically (temporary file + rename).

    `model` holds the weights a rollout uses ("model"); with a weight average (`train.ema_decay`) the
    raw weights the optimizer updates go in as `train_model` ("train_model"), for --resume only.
    """
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": to_dict(cfg),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "normalizer": normalizer,
        "step": int(step),
        "optimizer": optimizer,
        "extra": extra or {},
    }
    if train_model is not None:
        train_model = getattr(train_model, "module", train_model)
        payload["train_model"] = {k: v.detach().cpu() for k, v in train_model.state_dict().items()}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


EXPORT_EXTRA = ("variant", "data_seeds", "selection_seeds", "sim_config", "condition", "expert", "best_val", "precision")  # what a rollout needs


def export_checkpoint(src: str | Path, dst: str | Path, raw: bool = False) -> dict:
    """A checkpoint to ship: the rollout weights, the config, the normalization and what evaluation
    checks (the training data's seeds, its simulator settings), without the optimizer state, the raw
    weights of a weight-averaged run or the training run's file lists. `raw` exports a weight-averaged
    run's raw weights as the rollout weights instead (to compare the two). -> what was written."""
    ck = read_checkpoint(src)
    if raw and "train_model" not in ck:
        raise UserError(f"checkpoint '{src}' has no raw weights apart from its rollout weights (it was trained "
                        f"without train.ema_decay, or is a step snapshot); export it without --raw.")
    extra = {k: ck["extra"][k] for k in EXPORT_EXTRA if k in ck["extra"]}
    extra["exported_from"] = {"path": Path(src).name, "step": int(ck["step"]), "raw_weights": raw,
                              "data": Path(str(ck["extra"].get("data", ""))).name}
    weights = ck["train_model"] if raw else ck["model"]
    payload = {"format": CHECKPOINT_FORMAT, "config": ck["config"], "model": weights, "normalizer": ck["normalizer"],
               "step": ck["step"], "optimizer": None, "extra": extra}
    with atomic_path(dst) as tmp:
        torch.save(payload, tmp)
    return payload


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict with `weights_only=True`; a missing, unreadable or other-format file is a UserError."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"checkpoint '{p}' does not exist; pass the path of a .pt file written by `cli.py train`.")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, foreign pickle
        raise UserError(f"checkpoint '{p}' cannot be read ({type(e).__name__}); it is corrupted or not a foretac checkpoint.") from None
    if not isinstance(ck, dict) or not {"format", "config", "model"} <= set(ck):
        raise UserError(f"checkpoint '{p}' is not a foretac checkpoint; pass a .pt file written by `cli.py train`.")
    if ck["format"] != CHECKPOINT_FORMAT:
        raise UserError(f"checkpoint '{p}' has format {ck['format']!r} but this code reads format {CHECKPOINT_FORMAT}; "
                        f"retrain the model with this code (`cli.py train`).")
    return ck


def reshaped_tensors(own: dict[str, torch.Tensor], other: dict[str, torch.Tensor]) -> list[str]:
    """Names the two state dicts share whose tensors differ in shape (an incompatible config)."""
    return [k for k in own if k in other and own[k].shape != other[k].shape]


# Config keys added after checkpoints were written, each with the value that reproduces the code those
# checkpoints were trained with (the key's absence is that code): (section, key, value before the key).
ADDED_KEYS = (("model", "expert_conditioning", "time"),  # before it, the expert read the flow time only
              ("eval", "ensemble", 0.0))  # before it, every rollout executed chunks (now ensembled by default)


def checkpoint_config(ck: dict) -> Config:
    """The Config a checkpoint (a `read_checkpoint` dict) was trained with, `ADDED_KEYS` filled in."""
    cfg = ck["config"]
    if isinstance(cfg, dict):
        for section, key, old in ADDED_KEYS:
            part = cfg.get(section)
            if isinstance(part, dict) and key not in part:
                cfg = {**cfg, section: {**part, key: old}}
    return from_dict(Config, cfg)


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[PolicyModule, Config, dict]:
    """-> (model in eval mode on `device`, its Config, the raw checkpoint dict). Checks that weights fit the config."""
    ck = read_checkpoint(path)
    cfg = checkpoint_config(ck)
    model = build_model(cfg)
    own = model.state_dict()
    missing = sorted(set(own) - set(ck["model"]))
    unexpected = sorted(set(ck["model"]) - set(own))
    reshaped = reshaped_tensors(own, ck["model"])
    if missing or unexpected or reshaped:
        what = (f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}" if unexpected else
                f"'{reshaped[0]}' has shape {list(ck['model'][reshaped[0]].shape)}, the config gives {list(own[reshaped[0]].shape)}")
        raise UserError(f"checkpoint '{path}' does not fit its own config ({what}); retrain it with this code (`cli.py train`).")
    model.load_state_dict(ck["model"])
    return model.to(device).eval(), cfg, ck


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when present, else cpu; 'cuda' without a GPU is a user error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("device 'cuda' was asked for but no CUDA GPU is available; use --device cpu or auto.")
    return torch.device(name)
