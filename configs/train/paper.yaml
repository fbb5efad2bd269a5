# The paper's schedule (spec §9.6): LaSOT + GOT-10k vottrain + COCO 2017 + TrackingNet at 1:1:1:1,
# 300 epochs × 60,000 samples, batch 64, AdamW 1e-4 (backbone 1e-5), StepLR ×0.1 at epoch 180.
# Point the roots at your copies (or set them under {shared}/...). Multi-GPU:
#   torchrun --nproc_per_node=4 -m tracker.train --config configs/train/paper.yaml
# (batch_size is per process; samples per epoch do not scale with the number of GPUs).
name: paper
model: configs/tsiamtpn.yaml
epochs: 300
samples_per_epoch: 60000
data:
  sampler: trident_pro
  max_gap: 150
  forbidden_roots: ["{shared}/clips"]
  datasets:
    - {kind: lasot, root: data/lasot, ratio: 1.0}
    - {kind: got10k, root: data/got10k/train, split_file: data/got10k/got10k_vot_train_split.txt, ratio: 1.0}
    - {kind: coco, root: data/coco, ratio: 1.0}
    - {kind: trackingnet, root: data/trackingnet, ratio: 1.0}
val:
  datasets:
    - {kind: got10k, root: data/got10k/train, split_file: data/got10k/got10k_vot_val_split.txt}
  samples: 10000
  every_epochs: 10
  batch_size: 64
phases:
  - {start_epoch: 0, template_size: 80, search_size: 320, batch_size: 64, freeze_backbone: false}
optim:
  lr: 1.0e-4
  backbone_lr_scale: 0.1
  weight_decay: 1.0e-5
  lr_drop_epoch: 180
  lr_drop_gamma: 0.1
  grad_clip: 0.1
runtime:
  device: auto
  amp: bf16
  channels_last: true
  num_workers: 8
  seed: 40
output:
  dir: runs/paper
  checkpoint_minutes: 30
  log_every_steps: 50
  keep_every_epochs: 25
