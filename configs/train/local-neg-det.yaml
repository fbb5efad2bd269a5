# Fine-tune of the shipped model (tsiamtpn-mnv2-local-v2) with five times the share of the aerial
# detection images (data ratio 0.5 instead of 0.1): each of their 600 boxes has dozens of look-alikes
# in the same image (cars of a parking lot), so a search crop off the target on the next car is only
# told apart by the templates. The local-neg recipe otherwise, at the training crops (80/320),
# backbone frozen, a quarter of local-neg's learning rate. Measured (BENCHMARKS.md, two seeds): held-out
# TRE up, dev clips down on both seeds; not shipped.
name: local-mnv2-neg-det
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 4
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
      ratio: 0.5
val:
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
  checkpoint: tracker/weights/tsiamtpn-mnv2-local-v2.safetensors
optim:
  lr: 5.0e-5
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 100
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
  seed: 45
output:
  dir: runs/local-mnv2-neg-det
  checkpoint_minutes: 10
  keep_every_epochs: 1
  log_every_steps: 10
