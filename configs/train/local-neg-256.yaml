# `local-neg-long` at 64/256 crops (5x search): a model trained at a cheaper size for the daemon's
# latency target (issue 5). Starts from the shipped model (trained at 80/320), backbone trained at
# 0.1x the LR, 40 % off-target crops; exports carry 64/256 as their input size. Outcome
# (2026-12-13, BENCHMARKS.md): held-out TRE AUC 37.0 at epoch 4, then 32.3 / 33.2 / 26.8 at epochs
# 6 / 8 / 10, below the shipped model with the `follow` crops (80/256 at 4x); not shipped. Compare
# checkpoints with `tsiamtpn eval --root ../shared/train --sequence person9 --sequence S1001
# --sequence BMX3 --sequence Bolt --tre 4`. Resume with `tsiamtpn train --config <this> --resume`.
name: local-mnv2-neg-256
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 16
samples_per_epoch: 2000
data:
  sampler: trident_pro
  max_gap: 150
  searches_per_template: 1
  distractor_prob: 0.4
  forbidden_roots: ["{shared}/clips"]
  datasets:
    - kind: local_video
      root: "{shared}/train"
      cache: runs/cache
      ratio: 1.0
      exclude: [person9, S1001, BMX3, Bolt]
    - kind: local_det
      root: "{shared}/train/det"
      ratio: 0.2
val:
  # Held-out training sequences (aerial UAV123, UAVDT, DTB70 and one ground-level OTB clip).
  datasets:
    - kind: local_video
      root: "{shared}/train"
      cache: runs/cache
      include: [person9, S1001, BMX3, Bolt]
  samples: 256
  every_epochs: 1
  batch_size: 16
phases:
  - {start_epoch: 0, template_size: 64, search_size: 256, batch_size: 16, freeze_backbone: false}
init:
  checkpoint: tracker/weights/tsiamtpn-mnv2-local-v2.safetensors
optim:
  lr: 1.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 12
  lr_drop_gamma: 0.1
  grad_clip: 0.1
  gate_lr_scale: 25.0
runtime:
  device: auto
  amp: bf16
  threads: 2
  channels_last: true
  compile: false
  num_workers: 1
  seed: 44
output:
  dir: runs/local-mnv2-neg-256
  checkpoint_minutes: 10
  keep_every_epochs: 2
  log_every_steps: 10
