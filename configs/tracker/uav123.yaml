# UAV123 (spec §8.2 table: U = 150, switches "c").
base: default
smoothing:
  enabled: false
correction:
  enabled: true
update:
  interval_frames: 150
