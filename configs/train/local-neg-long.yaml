# Longer continuation of `local-neg` from the shipped model (epoch 8 of local-neg), started at the
# end of the 2026-12-13 session for the next one (that run began from the same checkpoint in fp32):
# 320/80 crops only, more off-target crops (40 %) and detection images, and the backbone trained at
# 0.1× the LR (frozen in every earlier run). Resume with `tsiamtpn train --config <this> --resume`.
name: local-mnv2-neg-long
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 40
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
  - {start_epoch: 0, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: false}
init:
  checkpoint: tracker/weights/tsiamtpn-mnv2-local-v2.safetensors
optim:
  lr: 1.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 30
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
  seed: 43
output:
  dir: runs/local-mnv2-neg-long
  checkpoint_minutes: 10
  log_every_steps: 10
