# Second recipe for the project's default model, after a diagnosis of the first: the `local` and
# `local-ft` checkpoints scored the same held-out IoU with every sample's templates swapped for
# another sample's (0.390 vs 0.389): they box the salient object near the crop centre and ignore the
# templates. Two changes make the templates matter:
#   - data.distractor_prob: 30 % of the search crops are centred away from the target (on another
#     sequence's target, a look-alike of the same image, a random place), labelled with the target's
#     box if still in the crop, else all background, so only the templates tell "ours" apart;
#   - init.fusion_gate: the fusion's MPA gate γ starts open (0.5) instead of the spec's 0.
# It starts from the `local-ft` weights (runs/local-mnv2-ft/best.pt: train `local`, then `local-ft`
# first). Validation logs `iou_swapped`, the held-out IoU with swapped templates: the gap to `iou` is
# the template reliance. Crops at 256/64 first (≈1.7× the samples/s), then 320/80 as used at run time.
name: local-mnv2-neg
model: configs/tsiamtpn.yaml
model_overrides:
  backbone: {name: mobilenet_v2, pretrained: imagenet}
epochs: 10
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
  - {start_epoch: 6, template_size: 80, search_size: 320, batch_size: 16, freeze_backbone: true}
init:
  checkpoint: runs/local-mnv2-ft/best.pt
  fusion_gate: 0.5
optim:
  lr: 2.0e-4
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
  seed: 41
output:
  dir: runs/local-mnv2-neg
  checkpoint_minutes: 10
  log_every_steps: 10
