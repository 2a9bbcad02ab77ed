"""The typed configuration of a run: `ModelConfig`, `TrainConfig`, `EvalConfig`, gathered in `Config`.

- One dataclass per concern, a default on every field; `load_config` reads a YAML file into them with
  `common.from_dict`, so an unknown key or a wrong type is a `UserError` naming the key, and
  "section.key=value" overrides (`--set`) go through the same check.
- Imports only the standard library and common.py (no torch, no numpy): `cli.py --help`, the
  simulator and the data tools read a config without loading the model.
- Shape letters (D, E, K, O, H, P, ...) are those of the glossary at the top of foretac.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

from common import JOINTS, UserError, Variant, from_dict, load_yaml, parse_override, to_dict


MAX_STEPS = 600  # control steps: 10 s at 60 Hz, the longest default sim episode (sim.SimConfig.max_steps)
MAX_TOKENS_PER_VIEW = 1024  # (image_size / patch_size)², e.g. 256/8; the default model has 16
# Inclusive bounds of ModelConfig's integer fields: (low, high, why). The low ends are what each piece
# needs to exist or to see its input (an action expert of 0 layers would never read the observation,
# a silent failure like ACT's unused decoder layers). The high ends lie far above this model's sizes
# (π0.5's backbone is 2048 wide, 18 layers deep) and turn a typo such as 1e9 into a sentence instead
# of an allocator traceback or a hung build.
MODEL_INT_RANGES: dict[str, tuple[int, int, str]] = {
    "image_size": (8, 256, "the camera sizes that `collect --image-size` records"),
    "n_cams": (1, 8, ""),
    "state_dim": (1, 64, ""),
    "action_dim": (1, 64, ""),
    "width": (1, 4096, ""),
    "n_heads": (1, 4096, ""),
    "patch_size": (1, 256, ""),
    "vision_keypoints": (0, 256, "spatial-softmax keypoints per view; 0 turns the readout off"),
    "vit_layers": (0, 48, ""),
    "vl_layers": (0, 48, ""),
    "vocab_size": (2, 1_000_000, "bucket 0 is padding"),
    "max_text_tokens": (1, 512, ""),
    "state_bins": (2, 65_536, ""),
    "mlp_ratio": (1, 16, ""),
    "tactile_history": (1, MAX_STEPS, f"frames at 60 Hz; {MAX_STEPS} is the longest default episode"),
    "tactile_tokens": (1, 64, ""),
    "tactile_hidden": (1, 8192, ""),
    "forecaster_layers": (1, 48, "with 0 the forecast would not depend on the observation"),
    "horizon": (1, MAX_STEPS, f"steps at 60 Hz; {MAX_STEPS} is the longest default episode"),
    "expert_width": (1, 4096, ""),
    "expert_layers": (1, 48, "with 0 the action expert would never read the observation"),
    "flow_steps": (1, 1000, "each Euler step is one pass of the action expert per query"),
    "flow_samples": (1, 64, "each draw is one more pass of the action expert per training sample"),
    "act_latent": (1, 1024, ""),
}
MAX_BATCH = 4096  # samples per optimizer step and process, 128x the default 32: larger is a typo, not a batch
MAX_TRIALS = 10_000  # evaluate.eval_seed gives each task a block of 10,000 seeds; more trials would reuse the next task's
ENSEMBLE_DIMS = ("all", "arm")  # what temporal ensembling averages (EvalConfig.ensemble_dims)
MAX_ENSEMBLE = 10.0  # |m| of temporal ensembling: at 10 one of two chunks a step apart already holds e^-10 of the weight
SEED_LIMIT = 2 ** 32  # seeds lie in [0, 2³²): numpy refuses negative ones, and every seed this code derives stays in int64


@dataclass
class ModelConfig:
    """Everything that decides the network's structure and its loss.

    variant: which model of the paper's Tables I/II is built (same code path for all):
        foretac         bidirectional cross-attention + forecasting (the paper's model)
        vla             no tactile input at all (the fine-tuned VLA baseline)
        film            tactile features modulate z_VL by FiLM (TacFiLM-style baseline)
        gate            tactile tokens appended to the prefix, scaled by a contact-aware gate (TacVLA-style)
        concat          tactile tokens appended to the prefix (Table II, row 2)
        cross           z_VL attends to z_Tac only, no forecasting (Table II, row 3)
        cross_forecast  z_VL attends to z_Tac + forecasting (Table II, row 4)
        act             ACT (Zhao et al. 2023), no tactile input (Table I's fourth baseline; act.py)
    """

    variant: Variant = "foretac"
    # --- observation layout ---
    image_size: int = 64  # Hi = Wi, square RGB images, uint8
    n_cams: int = 2  # V: external + wrist (paper Sec. IV-A)
    state_dim: int = 7  # S: 6 joint positions + gripper opening
    action_dim: int = 7  # A: 6 joint-position targets + gripper command
    # --- backbone (stand-in for π0.5's SigLIP + PaliGemma) ---
    width: int = 128  # D, the width of every prefix token
    n_heads: int = 4  # attention heads of every block (backbone, fusion, forecaster, expert)
    patch_size: int = 16  # P = (image_size / patch_size)² tokens per view: 64/16 -> 4×4 = 16
    vision_stem: Literal["conv", "patch"] = "conv"  # how a patch becomes a token: "patch" embeds its pixels
    #   linearly (ViT); "conv" runs stride-2 3×3 convolutions first, one per `stem_channels` entry
    #   (Xiao et al. 2021, "Early convolutions help transformers see better"). Deviation: SigLIP uses linear
    #   patches, but it is pretrained; trained from scratch on ~100 demonstrations the conv stem localizes
    #   objects better.
    stem_channels: tuple[int, ...] = (8, 16, 32)  # output channels of the conv stem's stride-2 3×3
    #   convolutions, one entry per convolution (each halves the resolution); narrow, so that the stem
    #   stays a small part of a training step on a CPU
    vision_keypoints: int = 0  # Kp: spatial-softmax keypoints per view (Levine et al. 2016, the readout of
    #   robomimic's and Diffusion Policy's image encoders), read from the conv stem's feature map at 1/4 of the
    #   image (after its second convolution); their expected image coordinates become one more token per view,
    #   so that where an object lies in the wrist view reaches the backbone as numbers rather than as which of
    #   the 4×4 patches it falls in. Deviation: SigLIP has no such readout; 0 turns it off
    image_norm: Literal["fixed", "per_image"] = "fixed"  # how pixels enter the encoder: "fixed" maps 0..255
    #   to [-1, 1]; "per_image" subtracts each view's own mean and divides by its own standard deviation (over
    #   its pixels and channels), so that a darker or brighter picture of the same scene (the `low_light`
    #   condition's gain) gives the same input. Deviation: SigLIP normalizes with fixed constants, but it was
    #   pretrained on pictures under every lighting; an encoder trained from scratch on one brightness has not
    #   seen another
    image_shift: int = 2  # training augmentation: each view is translated by up to ± this many pixels
    #   (replicate padding, as in DrQ / Diffusion Policy's random crop); 0 turns it off
    vit_layers: int = 2  # per-view ViT blocks
    vl_layers: int = 2  # blocks over [z_vis; z_lan+pro] (Eq. 1)
    vocab_size: int = 1024  # hashed word buckets; 0 is padding
    max_text_tokens: int = 12  # instruction words kept (the text part of L)
    state_bins: int = 256  # π0.5 discretizes the normalized state into 256 bins over [-1, 1]
    state_encoding: Literal["linear", "bins", "bins+linear"] = "linear"  # how state token i is made:
    #   "bins" = π0.5 (Eq. 1): the embedding of s_i's bin; "linear" = s_i·w_i + b_i, a learned direction
    #   per state dim (π0 feeds the state continuously); "bins+linear" = their sum. Deviation: with ~100
    #   demonstrations most of the 256 bins per dim are seen a handful of times and neighbouring bins share
    #   nothing, so a joint that drifts one bin off the demonstrations meets an untrained embedding and the
    #   policy jumps; the linear token interpolates between the joint values it saw.
    mlp_ratio: int = 4  # hidden width of every transformer MLP, as a multiple of its input width
    # --- tactile (Sec. III-A) ---
    tactile_history: int = 10  # K
    tactile_tokens: int = 4  # tokens the tactile MLP emits
    tactile_hidden: int = 256  # hidden width of the tactile and future-tactile MLPs
    # --- forecaster (Sec. III-C) ---
    forecast_offsets: tuple[int, ...] = (5, 10, 15, 20)  # O, in control steps at 60 Hz
    forecaster_layers: int = 2
    forecast_loss_weight: float = 1.0  # weight of the ΔT MSE against the flow-matching MSE
    curriculum_switch: float = 0.75  # fraction of training that uses ground-truth future tokens (Sec. III-D)
    # --- action expert (flow matching) ---
    horizon: int = 20  # H, action chunk length at 60 Hz (1/3 s)
    expert_width: int = 128  # E
    expert_layers: int = 2
    flow_steps: int = 10  # Euler steps at inference
    flow_samples: int = 1  # training only: (t, ε) draws per observation in the flow-matching loss, all on
    #   one prefix, so that the vision, fusion and forecaster passes are paid once for k action-expert
    #   passes (k draws average out more of the loss's t and ε noise); `act` has no flow and ignores it
    expert_conditioning: Literal["time", "time+instruction"] = "time+instruction"  # what the expert's
    #   adaptive norms read: the flow time ("time", π0.5's, and what a checkpoint without the key gets), or
    #   also the instruction's mean word embedding (DiT's class label), so that every layer of the expert
    #   can switch with the task instead of only through cross-attention (results/: cap 0/20 -> 14/20).
    #   `act` has no flow expert and ignores it
    delta_actions: bool = True  # predict joint targets relative to the current joints (openpi's delta
    #   actions; the gripper stays absolute). The paper does not say.
    delta_gripper: bool = False  # with delta_actions, the gripper command too, relative to the measured
    #   closure (the same unit): a held grip is then its squeeze, 1 N per pad per 0.024, which the
    #   normalization spreads over ~2-3x more of [-1, 1] than the absolute command's 0..1
    delta_gripper_ref: Literal["closure", "command"] = "closure"  # with delta_gripper, what the gripper
    #   command is relative to: the measured closure (state dim 6), or the command in force (state dim 7,
    #   data collected with `sim.SimConfig.grip_command_state`, S = 8): holding a grip is then a change
    #   of 0 and a squeeze 1.5x harder a change proportional to the squeeze, whatever the chip
    action_frame: Literal["joint", "tcp"] = "joint"  # with delta_actions, what the six arm dims of a chunk
    #   are: joint targets relative to the joints at t ("joint"), or the TCP pose relative to the TCP at t
    #   ("tcp": translation in the base frame, rotation vector in the tool frame, `data.to_tcp_delta`),
    #   which the rollout turns into joint targets by inverse kinematics (`data.from_tcp_delta`)
    action_norm: Literal["dim", "step"] = "dim"  # quantile statistics of the delta chunks per action dim
    #   over all H steps ("dim", π0.5), or per chunk step and dim ("step"): a delta one step ahead is ~20x
    #   smaller than one 20 steps ahead, so with "dim" the executed first steps use a small part of [-1, 1]
    # --- ACT only (act.py) ---
    act_latent: int = 32  # Z, the CVAE's latent size (ACT: 32)
    act_kl_weight: float = 10.0  # β of L1 + β·KL (ACT: 10)
    # --- LoRA (Sec. III-D); 0 means full fine-tuning ---
    lora_rank: int = 0
    lora_alpha: float = 16.0

    def __post_init__(self) -> None:
        bad = [f"{k} {getattr(self, k)} must lie in {lo}..{hi}" + (f" ({why})" if why else "")
               for k, (lo, hi, why) in MODEL_INT_RANGES.items() if not lo <= getattr(self, k) <= hi]
        if bad:  # the checks below divide by these sizes
            raise ValueError("; ".join(bad))
        if self.image_size % self.patch_size:
            bad.append(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        elif (self.image_size // self.patch_size) ** 2 > MAX_TOKENS_PER_VIEW:
            n = self.image_size // self.patch_size
            bad.append(f"image_size/patch_size {self.image_size}/{self.patch_size} gives {n * n} tokens per view, more "
                       f"than the {MAX_TOKENS_PER_VIEW} that keep attention's memory in bounds; raise patch_size")
        if self.vision_stem not in ("conv", "patch"):
            bad.append(f"vision_stem {self.vision_stem!r} must be 'conv' or 'patch'")
        if self.state_encoding not in ("linear", "bins", "bins+linear"):
            bad.append(f"state_encoding {self.state_encoding!r} must be 'linear', 'bins' or 'bins+linear'")
        if self.vision_stem == "conv":
            n = len(self.stem_channels)
            if n < 1 or any(not 1 <= int(c) <= 1024 for c in self.stem_channels):
                bad.append(f"stem_channels {list(self.stem_channels)} must be one or more channel counts in 1..1024")
            elif self.patch_size % 2 ** n:
                bad.append(f"vision_stem 'conv' with {n} stride-2 convolutions (stem_channels) needs a patch_size "
                           f"that is a multiple of {2 ** n}, got {self.patch_size}")
        if self.vision_keypoints and self.vision_stem != "conv":
            bad.append(f"vision_keypoints {self.vision_keypoints} needs vision_stem 'conv' (the keypoints are read from "
                       f"its feature map); set vision_keypoints=0 or vision_stem=conv")
        if not 0 <= self.image_shift < self.image_size // 2:
            bad.append(f"image_shift {self.image_shift} must lie in [0, image_size/2)")
        if self.width % self.n_heads or self.expert_width % self.n_heads:
            bad.append(f"width {self.width} and expert_width {self.expert_width} must be multiples of n_heads {self.n_heads}")
        if not 0.0 <= self.curriculum_switch <= 1.0:
            bad.append(f"curriculum_switch {self.curriculum_switch} must lie in [0, 1]")
        if not (math.isfinite(self.forecast_loss_weight) and self.forecast_loss_weight >= 0.0):
            bad.append(f"forecast_loss_weight {self.forecast_loss_weight} must be a finite number >= 0 (0 turns the "
                       f"forecast loss off)")
        if not 1 <= len(self.forecast_offsets) <= 32 or any(not 1 <= o <= MAX_STEPS for o in self.forecast_offsets):
            bad.append(f"forecast_offsets {list(self.forecast_offsets)} must be 1 to 32 step offsets in 1..{MAX_STEPS}")
        if not 0 <= self.lora_rank <= min(self.width, self.expert_width):
            bad.append(f"lora_rank {self.lora_rank} must lie in 0..{min(self.width, self.expert_width)} (0 is full "
                       f"fine-tuning; a rank above width and expert_width adds nothing)")
        if not 0.0 < self.lora_alpha <= 1024.0:  # also refuses nan
            bad.append(f"lora_alpha {self.lora_alpha} must lie in (0, 1024]: the adapters' output is scaled by "
                       f"lora_alpha / lora_rank (common values are 8 to 64)")
        if not (math.isfinite(self.act_kl_weight) and self.act_kl_weight >= 0.0):
            bad.append(f"act_kl_weight {self.act_kl_weight} must be a finite number >= 0 (ACT uses 10)")
        if self.variant == "act" and self.lora_rank > 0:
            bad.append("variant 'act' trains from scratch; LoRA (lora_rank > 0) applies to the VLA family only")
        if self.delta_gripper and not self.delta_actions:
            bad.append("delta_gripper needs delta_actions (set model.delta_actions=true)")
        if self.delta_gripper_ref not in ("closure", "command"):
            bad.append(f"delta_gripper_ref {self.delta_gripper_ref!r} must be 'closure' or 'command'")
        elif self.delta_gripper_ref == "command" and not self.delta_gripper:
            bad.append("delta_gripper_ref 'command' needs delta_gripper (set model.delta_gripper=true)")
        elif self.delta_gripper_ref == "command" and self.state_dim < JOINTS + 2:
            bad.append(f"delta_gripper_ref 'command' reads the gripper command from state dim {JOINTS + 1}, so it "
                       f"needs state_dim >= {JOINTS + 2}, got {self.state_dim} (set model.state_dim=8 and collect "
                       f"with --sim-set grip_command_state=true)")
        if self.action_frame not in ("joint", "tcp"):
            bad.append(f"action_frame {self.action_frame!r} must be 'joint' or 'tcp'")
        elif self.action_frame == "tcp" and not self.delta_actions:
            bad.append("action_frame 'tcp' predicts the TCP relative to its pose at t: it needs delta_actions=true")
        if self.expert_conditioning not in ("time", "time+instruction"):
            bad.append(f"expert_conditioning {self.expert_conditioning!r} must be 'time' or 'time+instruction'")
        if self.action_norm == "step" and not self.delta_actions:
            bad.append("action_norm 'step' needs delta_actions: absolute targets look alike at every chunk step")
        if bad:
            raise ValueError("; ".join(bad))

    @property
    def delta_dims(self) -> int:
        """How many leading action dims a chunk holds relative to the state: 0, the joints, or joints + gripper."""
        return (JOINTS + int(self.delta_gripper)) if self.delta_actions else 0

    @property
    def gripper_ref(self) -> int:
        """The state dim a relative gripper command is taken from: the closure (JOINTS) or the command (JOINTS + 1)."""
        return JOINTS + int(self.delta_gripper_ref == "command")

    # Which pieces a variant has; one place, read by the model and the tests.
    @property
    def uses_tactile(self) -> bool:
        return self.variant not in ("vla", "act")

    @property
    def uses_forecast(self) -> bool:
        return self.variant in ("foretac", "cross_forecast")


@dataclass
class TrainConfig:
    """Optimization. AdamW, linear warmup then cosine decay to `min_lr_ratio`·lr, gradient clipping."""

    steps: int = 12000  # about 28 min for foretac on 70 demonstrations a task, 2 CPU cores (results/)
    batch_size: int = 32  # B
    lr: float = 3e-4
    min_lr_ratio: float = 0.1
    weight_decay: float = 0.01
    warmup_steps: int = 200  # capped at steps // 10 so that short runs are not all warmup
    grad_clip: float = 1.0
    ema_decay: float = 0.999  # > 0 keeps an exponential moving average of the weights (Polyak averaging,
    #   as diffusion_policy and openpi do), used for validation, best.pt and every rollout; the raw weights
    #   stay in the checkpoint for --resume; 0 turns it off. The decay warms up as
    #   min(ema_decay, (1 + n)/(10 + n)). results/: 50.0 % against 32.5 % for the same run's raw weights
    seed: int = 0
    val_fraction: float = 0.1  # episodes held out for validation loss and forecast MAE
    log_every: int = 20
    val_every: int = 500
    ckpt_every: int = 500
    keep_every: int = 0  # > 0 also keeps the rollout weights of every keep_every-th step and of the last as
    #   step_NNNNNN.pt (no optimizer state), the candidates `cli.py select` rolls out on validation seeds;
    #   0 keeps none. A --resume may turn it on or off
    val_batches: int = 8
    init: str | None = None  # checkpoint to initialize from (e.g. a trained `vla`), LoRA applies on top
    tasks: tuple[str, ...] = ()  # train on these tasks' episodes of the data folder only (all when empty):
    #   one task alone, or two, as the diagnosis of what sharing one model costs (results/)
    precision: Literal["fp32", "bf16", "auto"] = "fp32"  # bf16: the training step's matrix products in
    #   bfloat16 (torch.autocast; weights, optimizer, validation and rollouts stay fp32, attention too on a
    #   CPU). Faster only where the CPU or GPU multiplies bf16 natively; on an AVX2-only CPU it ran at
    #   0.11x fp32's samples/s. auto picks bf16 only where it is native (`train.resolve_precision`);
    #   `cli.py speed` measures both

    def __post_init__(self) -> None:
        bad = []
        if self.steps < 1:
            bad.append(f"steps {self.steps} must be at least 1")
        if not 1 <= self.batch_size <= MAX_BATCH:
            bad.append(f"batch_size {self.batch_size} must lie in 1..{MAX_BATCH} (per process; the default is 32)")
        if not 0 <= self.seed < SEED_LIMIT:
            bad.append(f"seed {self.seed} must lie in 0..{SEED_LIMIT - 1}")
        if self.precision not in ("fp32", "bf16", "auto"):
            bad.append(f"precision {self.precision!r} must be 'fp32', 'bf16' or 'auto'")
        if not 0.0 <= self.val_fraction < 1.0:
            bad.append(f"val_fraction {self.val_fraction} must lie in [0, 1)")
        if not (math.isfinite(self.lr) and 0.0 < self.lr <= 1.0):
            bad.append(f"lr {self.lr} must be a finite number in (0, 1] (the default is 3e-4)")
        if not (math.isfinite(self.min_lr_ratio) and 0.0 <= self.min_lr_ratio <= 1.0):
            bad.append(f"min_lr_ratio {self.min_lr_ratio} must lie in [0, 1]")
        if not 0.0 <= self.weight_decay <= 1.0:  # also refuses nan
            bad.append(f"weight_decay {self.weight_decay} must lie in [0, 1]: AdamW multiplies every weight by "
                       f"1 - lr·weight_decay each step (typical values are 0.01 to 0.1)")
        if not (math.isfinite(self.grad_clip) and self.grad_clip > 0.0):
            bad.append(f"grad_clip {self.grad_clip} must be a finite number > 0")
        if not 0.0 <= self.ema_decay < 1.0:  # also refuses nan
            bad.append(f"ema_decay {self.ema_decay} must lie in [0, 1): 0 turns the weight average off, typical "
                       f"values are 0.99 to 0.9999")
        if self.warmup_steps < 0:
            bad.append(f"warmup_steps {self.warmup_steps} must be >= 0")
        if self.keep_every < 0:
            bad.append(f"keep_every {self.keep_every} must be >= 0 (0 keeps no step snapshots)")
        for k in ("log_every", "val_every", "ckpt_every", "val_batches"):
            if getattr(self, k) < 1:
                bad.append(f"{k} {getattr(self, k)} must be at least 1")
        if not all(self.tasks):
            bad.append(f"tasks {list(self.tasks)} holds an empty name; name tasks of the data folder (empty list: all)")
        elif len(set(self.tasks)) != len(self.tasks):
            bad.append(f"tasks {list(self.tasks)} must name each task once (empty: every task of the data)")
        self.tasks = tuple(sorted(self.tasks))  # a set of tasks: the order changes nothing, so it is not a setting
        if bad:
            raise ValueError("; ".join(bad))


@dataclass
class EvalConfig:
    """Closed-loop evaluation in the simulator."""

    replan: int = 1  # query the policy every `replan` steps (1: every step, for ensembling; 10: chunks of 10)
    trials: int = 20
    seed: int = 1_000_000_000  # evaluation seeds start here; `collect` seeds (seed·10⁶ + …) stay below it for --seed < 1000
    ensemble: float = 0.01  # temporal ensembling weight m (ACT's 0.01, the default since it won 93 episodes to
    #   47 over six checkpoints, results/ 2026-12-18); 0 executes the newest chunk as it is;
    #   m > 0 weights older predictions more (ACT), m < 0 newer ones
    ensemble_dims: Literal["all", "arm"] = "all"  # what ensembling averages: every action dim, or the six arm
    #   dims only, the gripper then coming from the newest chunk (an average of "closed" and "open"
    #   predictions is a half-open gripper that opens late)
    arm_window: int = 0  # ensembling averages the six arm dims over the newest `arm_window` chunks only (0: every
    #   chunk that still predicts the step, up to H), the gripper over every chunk (or the newest, by
    #   ensemble_dims): a new plan of the arm (a lift after a grasp) then takes over within that many
    #   queries instead of being averaged with up to H − 1 older predictions that hold it where it was
    noise: Literal["fresh", "fixed"] = "fresh"  # a new flow-noise draw per query, or the episode's draw every time

    def __post_init__(self) -> None:
        bad = []
        if self.replan < 1:
            bad.append(f"replan {self.replan} must be at least 1")
        if not 1 <= self.trials <= MAX_TRIALS:
            bad.append(f"trials {self.trials} must lie in 1..{MAX_TRIALS} (each task has a block of {MAX_TRIALS} "
                       f"evaluation seeds)")
        if not 0 <= self.seed < SEED_LIMIT:
            bad.append(f"seed {self.seed} must lie in 0..{SEED_LIMIT - 1}")
        if not (math.isfinite(self.ensemble) and abs(self.ensemble) <= MAX_ENSEMBLE):
            bad.append(f"ensemble {self.ensemble} must be a finite number in [-{MAX_ENSEMBLE}, {MAX_ENSEMBLE}] (0 turns "
                       f"temporal ensembling off; ACT uses 0.01)")
        if self.ensemble_dims not in ENSEMBLE_DIMS:
            bad.append(f"ensemble_dims {self.ensemble_dims!r} must be 'all' (every action dim) or 'arm' (the gripper "
                       f"from the newest chunk)")
        if isinstance(self.arm_window, bool) or not isinstance(self.arm_window, int) or self.arm_window < 0:
            bad.append(f"arm_window {self.arm_window!r} must be a whole number of chunks, at least 0 (0 "
                       f"averages every chunk that predicts the step)")
        if self.noise not in ("fresh", "fixed"):
            bad.append(f"noise {self.noise!r} must be 'fresh' or 'fixed'")
        if bad:
            raise ValueError("; ".join(bad))


@dataclass
class Config:
    """The whole configuration; YAML sections `model`, `train`, `eval` and the top-level `device`."""

    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    device: Literal["auto", "cpu", "cuda"] = "auto"

    def __post_init__(self) -> None:
        if self.eval.replan > self.model.horizon:
            raise ValueError(f"eval.replan {self.eval.replan} exceeds model.horizon {self.model.horizon}: "
                             f"the policy would run out of its chunk between queries")


# A variant's own settings, applied over the YAML file and under --set: ACT is published with a query
# every step and temporal ensembling exp(-0.01 i) (Zhao et al. 2023), not the VLA family's open-loop chunks.
VARIANT_OVERRIDES: dict[str, tuple[str, ...]] = {"act": ("eval.replan=1", "eval.ensemble=0.01")}


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> Config:
    """Read a YAML config (defaults when `path` is None) and apply "section.key=value" overrides.

    Between the two come the variant's own settings (`VARIANT_OVERRIDES`), so `--set` still wins.
    An unknown key or a value of the wrong type raises `UserError` naming the key.
    """
    d = load_yaml(path) if path is not None else {}
    model_section = d.get("model") if isinstance(d.get("model"), dict) else {}
    parsed = [(ov, *parse_override(ov)) for ov in overrides]  # (text, keys, value), each parsed once
    variant = model_section.get("variant", ModelConfig.variant)
    for _, keys, value in parsed:
        if keys == ["model", "variant"]:
            variant = value
    own = [(ov, *parse_override(ov)) for ov in VARIANT_OVERRIDES.get(str(variant), ())]
    for ov, keys, value in [*own, *parsed]:
        node = d
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise UserError(f"override '{ov}' descends into '{k}', which is not a section.")
        node[keys[-1]] = value
    return from_dict(Config, d)


def config_diff(a: Config, b: Config, sections: Sequence[str] = ("model",)) -> list[str]:
    """Keys of the given sections whose values differ between two configs, as 'section.key'."""
    out = []
    for s in sections:
        da, db = to_dict(getattr(a, s)), to_dict(getattr(b, s))
        out += [f"{s}.{k}" for k in da if da[k] != db.get(k)]
    return out
