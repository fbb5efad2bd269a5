# Second stage of `local-neg-boxes`: its random-box samples taught the network to tell its template
# from the rest of the crop (held-out self-match: the target beat everything else in 92 % of own-
# frame crops at epoch 6, 74 % for the shipped model) but not to size boxes to objects (held-out
# TRE precision unchanged, success lower; dev clips boat1 and car16_1 lost 12-24 points). The
# `local-neg` data alone for 4,000 samples (LR 5e-5), from its last epoch, to re-learn the boxes.
name: local-mnv2-neg-boxes-ft
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 2
samples_per_epoch: 2000
data:
  sampler: trident_pro
  max_gap: 150
  searches_per_template: 1
  distractor_prob: 0.3
  forbidden_roots: ["{shared}/clips"]
  datasets:
    - kind: local_video
      root: "{shared}/train"
      cache: runs/cache
      ratio: 1.0
      exclude: [person9, S1001, BMX3, Bolt]
    - kind: local_det
      root: "{shared}/train/det"
      ratio: 0.1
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
  - {start_epoch: 0, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: true}
init:
  checkpoint: runs/local-mnv2-neg-boxes/epoch0008.pt
optim:
  lr: 5.0e-5
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 2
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
  seed: 48
output:
  dir: runs/local-mnv2-neg-boxes-ft
  checkpoint_minutes: 10
  keep_every_epochs: 1
  log_every_steps: 10
