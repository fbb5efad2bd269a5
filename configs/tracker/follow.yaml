# Follow-me drone use: the paper's temporal machinery plus lost / re-acquire. Not tuned on data
# yet: the thresholds are starting points to revisit once trained weights exist.
base: default
smoothing:
  enabled: true
correction:
  enabled: true
  max_corrections: null       # a long flight may need more than one correction
update:
  interval_frames: 50
recovery:
  enabled: true
