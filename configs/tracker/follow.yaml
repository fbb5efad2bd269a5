# Follow-me drone use, the daemon's preset: the paper's temporal machinery plus lost / re-acquire,
# and a search crop sized for the companion's latency budget.
base: default
# Search crops of 4× the target (the paper: 5×) at 256 px (the paper: 320): the target keeps the
# pixel scale the network was trained at (64 px per target side), with less context around it, and
# the network runs in ~0.65× the time (daemon capture-to-setpoint p95 median 47 ms on 2 cores, vs
# 68 for `follow-wide`). Box extents are rescaled for the narrower crop (tracker.runtime.tracker).
# With the shipped tsiamtpn-mnv2-local-v2 weights and the settings below, against `follow-wide`
# (the crops it was trained on; both with the size calibration): dev clips 52.4 vs 42.0 AUC
# one-pass (TRE 58.6 vs 53.6), held-out training sequences 53.1 vs 44.7 TRE AUC (BENCHMARKS.md).
network:
  template_size: 80
  search_size: 256
crops:
  search_factor: 4.0
# A strong motion prior (the paper: 0.01): the shipped model scores look-alikes nearly as high as
# its target, so the window's preference for staying put decides most frames. With the reported
# confidence the network's own score (not the blend), held-out TRE AUC by window weight at
# uncertain 0.3: 26.6 (0.2), 34.1 (0.4), 39.5 (0.5), 36.7 (0.6), 34.4 (0.7); dev clips 55.9-56.9.
hanning_factor: 0.5
# This model's score is a weak sign of being on target (held-out: 17 % of frames with IoU > 0.5
# score below 0.3, and 39 % of frames off the target score above it), so the tracker calls a frame
# uncertain only below 0.1: at 0.3 it declared the target lost on good stretches and the wide
# re-acquisition search then jumped to look-alikes (held-out TRE 39.5 at 0.3, 42.7 at 0.15,
# 49.4 at 0.1; dev clips 56.8 / 57.5 / 57.4; without recovery 49.8 / 55.8).
health:
  uncertain_conf_th: 0.1
smoothing:
  enabled: true
correction:
  enabled: true
  max_corrections: null       # a long flight may need more than one correction
update:
  interval_frames: 50
recovery:
  enabled: true
# The shipped model's boxes are biased per target: the median log area ratio to the ground truth
# while on target ranged -0.54 to +0.51 across held-out and dev-clip segments (BMX3's rider and
# bag boxed ~0.65× too small, Couple and Bolt ~1.4× too large), which caps IoU and would read as a
# range change to the follow law. Reported boxes are scaled to the operator's first box (median of
# 7 first-frame crops; the search itself is unchanged). Against without, AUC: dev clips one-pass
# 52.4 vs 50.7, TRE 58.6 vs 57.4; held-out one-pass 47.7 vs 46.6, TRE 53.1 vs 49.4; centre
# precision unchanged by construction (BENCHMARKS.md).
size_calibration:
  enabled: true
# Two dev-clip targets the shipped model hardly sees even in their own first frame (truck2, a dark
# truck on a dark road, selection score 0.012; S0601, a white van among white vans, 0.004) go lost
# within frames. For a target scoring below 0.05 at selection the head's final layer is refitted to
# it (logistic regression on the first frame's crops around and away from it; 400 Adam steps;
# initialize 0.35 s instead of 0.2 s); every other target keeps the network's own layer. Against
# without: dev clips one-pass 55.6 / 80.8 P@20 vs 52.4 / 74.2, TRE 61.0 vs 58.6; held-out TRE 56.7
# vs 53.1. Refitting every target lost on the held-out sequences (45.9). The step count was chosen
# on truck2 and S0601 themselves (BENCHMARKS.md "First-frame classifier fit").
classifier_fit:
  enabled: true
  max_selection_score: 0.05
  steps: 400
