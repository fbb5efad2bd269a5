# The paper's ShuffleNetV2 backbone with the `local-neg` recipe: the Table 8 comparison on our data.
# No ImageNet ShuffleNetV2 exists offline, so its backbone is distilled from the ImageNet MobileNetV2
# on training crops first:
#   python -m tracker.train.distill --config configs/train/local.yaml --steps 1200 \
#       --out runs/distill/shufflenet_v2_distilled.pth
# TPN, fusion and head start from the `local-neg` MobileNetV2 model (init.partial: same shapes, since
# both backbones feed the same 192-channel bottleneck output); the bottleneck starts fresh. The
# backbone is frozen for one epoch while the new bottleneck settles, then trains at 0.1× the LR.
name: local-shufflenet-neg
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: shufflenet_v2, pretrained: runs/distill/shufflenet_v2_distilled.pth}
epochs: 6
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
  - {start_epoch: 1, template_size: 64, search_size: 256, batch_size: 16, freeze_backbone: false}
  - {start_epoch: 4, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: false}
init:
  checkpoint: runs/local-mnv2-neg/best.pt
  partial: true
optim:
  lr: 2.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 5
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
  seed: 42
output:
  dir: runs/local-shufflenet-neg
  checkpoint_minutes: 10
  log_every_steps: 10
