# Fine-tune of the `local` run: copy runs/local-mnv2/best.pt to runs/local-mnv2-ft/last.pt, then
#   tsiamtpn train --config configs/train/local-ft.yaml --resume
# (a resumed run takes its learning rates and schedule from this file). 320/80 crops only, the LR kept
# at 2e-4 (no drop), and the MPA gates γ at 100× the LR, because in the `local` run they stayed at
# 0.01–0.05 and the template hardly reached the head. Measured 2026-12-13: held-out IoU 0.385 at 14k
# samples (best of both runs), but 35.6 AUC / 48.7 P@20 on the dev clips (follow preset), below the
# shipped tsiamtpn-mnv2-local (40.6 / 63.4): not shipped.
name: local-mnv2-ft
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 40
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
  - {start_epoch: 0, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: true}
optim:
  lr: 2.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 100
  lr_drop_gamma: 0.1
  grad_clip: 0.1
  gate_lr_scale: 100.0
runtime:
  device: auto
  amp: bf16
  threads: 2
  channels_last: true
  compile: false
  num_workers: 1
  seed: 40
output:
  dir: runs/local-mnv2-ft
  checkpoint_minutes: 10
  log_every_steps: 10
