# Follow-me drone use: the paper's temporal machinery plus lost / re-acquire. The recovery
# thresholds are starting points, not yet tuned on data.
base: default
# A stronger motion prior than the paper's 0.01: with the shipped tsiamtpn-mnv2-local weights it
# measured 40.6 AUC / 63.6 P@20 on ../shared/clips (dev set) against 35.6 / 54.9 at 0.01
# (BENCHMARKS.md). The under-trained network uses its templates weakly, so position matters more.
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
