# Follow-me drone use, the daemon's preset: the paper's temporal machinery plus lost / re-acquire,
# and a search crop sized for the companion's latency budget.
base: default
# Search crops of 4× the target (the paper: 5×) at 256 px (the paper: 320): the target keeps the
# pixel scale the network was trained at (64 px per target side), with less context around it, and
# the network runs in ~0.65× the time (daemon capture-to-setpoint p95 median 47 ms on 2 cores, vs
# 68 for `follow-wide`). Box extents are rescaled for the narrower crop (tracker.runtime.tracker).
# With the shipped tsiamtpn-mnv2-local-v2 weights, against `follow-wide` (the crops it was trained
# on): dev clips 51.1 vs 41.2 AUC one-pass (TRE 55.5 vs 52.9), held-out training sequences 34.1 vs
# 40.4 TRE AUC: a tie over the 14 sequences together (BENCHMARKS.md).
network:
  template_size: 80
  search_size: 256
crops:
  search_factor: 4.0
# A stronger motion prior than the paper's 0.01. Held-out TRE with these crops: 34.1 at 0.2, 34.0
# at 0.1 (a tie; 0.2 also scored higher on the dev clips, which were seen when choosing).
hanning_factor: 0.2
smoothing:
  enabled: true
correction:
  enabled: true
  max_corrections: null       # a long flight may need more than one correction
update:
  interval_frames: 50
recovery:
  enabled: true
