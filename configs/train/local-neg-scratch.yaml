# The shipped recipe (`local-neg`: 30 % off-target crops, the MPA gate γ opened at 0.5) in one run
# from the ImageNet backbone, instead of the three-run chain local → local-ft → local-neg whose
# intermediate checkpoints live only in runs/ (gone on a fresh machine). 24,000 samples, about
# 1.3 h on 2 idle cores: 256/64 crops first, then 320/80 as used at run time, the LR dropped ×0.1
# for the last two epochs. Every epoch is kept for the held-out TRE selection. Measured 2026-12-14
# (BENCHMARKS.md): best epoch (epoch0011.pt) held-out TRE 49.9 AUC vs the shipped 48.6 on the same
# machine, dev clips 46.2 vs 56.5: not shipped.
name: local-mnv2-neg-scratch
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 12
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
  - {start_epoch: 0, template_size: 64, search_size: 256, batch_size: 16, freeze_backbone: true}
  - {start_epoch: 9, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: true}
init:
  fusion_gate: 0.5
optim:
  lr: 2.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 10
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
  seed: 41
output:
  dir: runs/local-mnv2-neg-scratch
  checkpoint_minutes: 10
  log_every_steps: 10
  keep_every_epochs: 1
