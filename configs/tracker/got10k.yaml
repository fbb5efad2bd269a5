# GOT-10k test (spec §8.2 table: U = 25, switches "s").
base: default
smoothing:
  enabled: true
correction:
  enabled: false
update:
  interval_frames: 25
