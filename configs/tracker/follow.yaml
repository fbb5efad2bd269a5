# Follow-me drone use: the paper's temporal machinery plus lost / re-acquire. The recovery
# thresholds are starting points, not yet tuned on data.
base: default
# A stronger motion prior than the paper's 0.01. With the shipped tsiamtpn-mnv2-local-v2 weights,
# chosen on the held-out training sequences (person9, S1001, BMX3, Bolt): 36.2 AUC at 0.1 vs 35.9 at
# 0.2; on the dev clips 41.1 vs 39.7 (BENCHMARKS.md).
hanning_factor: 0.1
smoothing:
  enabled: true
correction:
  enabled: true
  max_corrections: null       # a long flight may need more than one correction
update:
  interval_frames: 50
recovery:
  enabled: true
