# The paper's ShuffleNetV2 backbone on the local data (Table 8 comparison with local.yaml). No
# ImageNet ShuffleNetV2 is available offline: distil one from the ImageNet MobileNetV2 first,
#   python -m tracker.train.distill --config configs/train/local.yaml --steps 3000 \
#       --out runs/distill/shufflenet_v2_distilled.pth
# or set pretrained: null for random init. Its backbone trains (at 0.1× LR) from the start, since a
# distilled or random backbone is not a finished feature extractor.
name: local-shufflenet
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: shufflenet_v2, pretrained: runs/distill/shufflenet_v2_distilled.pth}
epochs: 20
samples_per_epoch: 2000
data:
  sampler: trident_pro
  max_gap: 150
  searches_per_template: 1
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
  - {start_epoch: 0, template_size: 64, search_size: 256, batch_size: 16, freeze_backbone: false}
  - {start_epoch: 5, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: false}
optim:
  lr: 2.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 6
  lr_drop_gamma: 0.1
  grad_clip: 0.1
  # The MPA gates γ start at 0 and move ~lr per step: at 2e-4 they reached only 0.015 after 375
  # steps, so hardly any template information reached the head. 25× opens them within ~100 steps.
  gate_lr_scale: 25.0
runtime:
  device: auto
  amp: bf16
  threads: 2
  channels_last: true
  compile: false
  num_workers: 1
  seed: 40
output:
  dir: runs/local-shufflenet
  checkpoint_minutes: 10
  log_every_steps: 10
