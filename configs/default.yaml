# Default ForeTac-VLA configuration: the size that meets the speed targets on 2 CPU cores.
# Every key is documented on its dataclass in config.py (ModelConfig, TrainConfig, EvalConfig).
device: auto
model:
  variant: foretac
  image_size: 64
  n_cams: 2
  width: 128
  n_heads: 4
  patch_size: 16
  vision_stem: conv
  stem_channels: [8, 16, 32]
  vision_keypoints: 0
  image_shift: 2
  image_norm: fixed
  vit_layers: 2
  vl_layers: 2
  state_encoding: linear
  tactile_history: 10
  tactile_tokens: 4
  forecast_offsets: [5, 10, 15, 20]
  forecaster_layers: 2
  forecast_loss_weight: 1.0
  curriculum_switch: 0.75
  horizon: 20
  expert_width: 128
  expert_layers: 2
  flow_steps: 10
  flow_samples: 1
  expert_conditioning: time+instruction
  delta_actions: true
  lora_rank: 0
train:
  steps: 12000
  batch_size: 32
  lr: 3.0e-4
  warmup_steps: 200
  grad_clip: 1.0
  ema_decay: 0.999
  seed: 0
eval:
  # ACT's temporal ensembling: query every step, average every stored chunk's prediction for it, the
  # i-th oldest weighted exp(-0.01 i). On six paper-size checkpoints 93 evaluation episodes succeeded
  # only so and 47 only in chunks of 10 (results/, 2026-12-18); --replan 10 --ensemble 0 gives chunks.
  replan: 1
  ensemble: 0.01
  trials: 20
