# Fine-tune of the shipped model (its own crops, 80/320 at 5x) with random-box views added: a
# third of the samples are a random box (16 px to 0.3 of the frame, aspect up to 3) on a training
# frame, template and search cut from that frame (tracker.train.readers.RandomBoxViews). The
# shipped model scores the target's own frame below 0.5 in 29 % of held-out cases: it learnt
# what the 36 targets look like more than how to match its templates; a random box has no class
# to learn. Backbone frozen, 30 % off-target crops as in `local-neg`.
name: local-mnv2-neg-boxes
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 8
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
    - kind: local_video_boxes
      root: "{shared}/train"
      cache: runs/cache
      ratio: 0.55
      exclude: [person9, S1001, BMX3, Bolt]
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
  checkpoint: tracker/weights/tsiamtpn-mnv2-local-v2.safetensors
optim:
  lr: 1.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 6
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
  seed: 47
output:
  dir: runs/local-mnv2-neg-boxes
  checkpoint_minutes: 10
  keep_every_epochs: 1
  log_every_steps: 10
