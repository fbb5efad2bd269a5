# T-SiamTPN tracker defaults: the reference code's settings (spec §8.2). Every key is here; the
# per-benchmark presets beside this file override only what differs (`base: default`).
# Frames are RGB uint8 H×W×3; the network's input sizes (80 / 320 px) come from the model config
# unless `network` sets them.
hanning_factor: 0.01          # score = (1 − h)·p + h·hanning
shape_penalty: 0.0            # beyond the paper: rank by p·exp(−k·(size·aspect change − 1)); 0 = off
crops:
  template_factor: 1.5        # template crop side = ceil(sqrt(w·h)·factor), resized to 80 px
  search_factor: 5.0          # search crop, resized to 320 px
  clip_margin_px: 10.0        # output box clipped to the frame, keeping at least this size (0..64)
smoothing:                    # paper Alg. 1
  enabled: true
  alpha: 0.9
correction:                   # paper Alg. 2
  enabled: false
  theta_d: 1.5                # centre jump > θ_d × previous diagonal → correct
  theta_s: 2.0                # area growth > θ_s → correct (shrinkage is not tested)
  max_corrections: 1          # per sequence, as in the reference code; null = unlimited
update:                       # paper Alg. 3
  enabled: true
  interval_frames: 150        # U
  conf_th: 0.75               # strict >, on the confidence (the network's score at the chosen point)
health:
  uncertain_conf_th: 0.3      # conf below this → state "uncertain"
  weak_selection_score: 0.02  # first-frame score below this → a "weak selection" warning (needs size_calibration)
recovery:                     # lost / re-acquire, beyond the paper (see follow.yaml)
  enabled: false
  lost_after_frames: 10       # K consecutive uncertain frames → "lost"
  reacquire_conf_th: 0.5
  widen_factors: [7.5, 10.0]  # wider search factors tried in turn around the last confident box
  frames_per_widen: 5
  scan_tiles_per_frame: 2     # then a coarse whole-frame scan with the static template
  scan_overlap: 0.25
size_calibration:             # beyond the paper: reported boxes × given / network's first-frame box
  enabled: false
  strength: 1.0               # exponent on the gain (0 = no effect)
  max_gain: 1.5               # per axis, either way
classifier_fit:               # beyond the paper: the final classification layer refitted to the first frame
  enabled: false
  max_selection_score: null   # refit only targets scoring below this at selection (needs size_calibration); null = all
  steps: 50                   # Adam steps of the logistic regression
  learning_rate: 0.01
  l2: 0.01                    # pull toward the trained weights
  away_crops: 4               # first-frame crops 2.5 target sizes off the target (background only)
network:                      # crop resolutions fed to the network
  template_size: null         # null: the model's own (80); set both or neither, multiples of 16
  search_size: null           # null: the model's own (320); per-frame cost grows with its square
