# A tiny model for tests and smoke runs: same structure as default.yaml, a fraction of the size.
device: cpu
model:
  image_size: 32
  width: 32
  n_heads: 2
  patch_size: 16
  vit_layers: 1
  vl_layers: 1
  tactile_tokens: 2
  tactile_hidden: 64
  forecaster_layers: 1
  horizon: 8
  expert_width: 32
  expert_layers: 1
  flow_steps: 4
  max_text_tokens: 8
  vocab_size: 128
  state_bins: 256
train:
  steps: 20
  batch_size: 4
  warmup_steps: 2
  ema_decay: 0.0  # a few steps: the raw weights, so that tests see what each step changed
  log_every: 5
  val_every: 10
  ckpt_every: 10
  val_batches: 1
eval:
  replan: 4
  ensemble: 0.0  # the tests' rollouts execute chunks of 4 unless they ask for ensembling
