# The project's default model, trained on ../shared/train only (never on ../shared/clips).
# MobileNetV2 ImageNet backbone, frozen (the data are far too few to fine-tune it); a curriculum at
# 256/64 crops first (7.2 vs 4.3 samples/s at 320/80 on 2 idle cores, batch 8, bf16), then 320/80 as
# used at run time. The schedule is sized for the ~2.5 h this session's shared CPUs allow.
name: local-mnv2
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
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
  - {start_epoch: 0, template_size: 64, search_size: 256, batch_size: 16, freeze_backbone: true}
  - {start_epoch: 5, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: true}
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
  dir: runs/local-mnv2
  checkpoint_minutes: 10
  log_every_steps: 10
