# Fine-tune of the shipped model at the daemon's crop geometry (`follow`: 80/256 px, search crops
# of 4x the target instead of 5x), so the network learns box sizes at that context instead of
# the runtime rescaling them. The backbone stays frozen (`local-neg-256` trained it and overfit
# the 36 sequences after 4 epochs); 40 % off-target crops; centre jitter scaled with the factor
# (4.5 x 4/5) so the target sits in the crop as often as at 5x. Exports carry factor 4 and 80/256.
# Compare checkpoints with `tsiamtpn eval --root ../shared/train --sequence person9 --sequence S1001
# --sequence BMX3 --sequence Bolt --tre 4 --preset follow`. Resume with `--resume`.
name: local-mnv2-neg-sf4
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 10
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
augment:
  search_factor: 4.0
  center_jitter: 3.6
phases:
  - {start_epoch: 0, template_size: 80, search_size: 256, batch_size: 16, freeze_backbone: true}
init:
  checkpoint: tracker/weights/tsiamtpn-mnv2-local-v2.safetensors
optim:
  lr: 1.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 8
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
  dir: runs/local-mnv2-neg-sf4
  checkpoint_minutes: 10
  keep_every_epochs: 1
  log_every_steps: 10
