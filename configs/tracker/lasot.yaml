# LaSOT (spec §8.2 table: U = 150, switches "s").
base: default
smoothing:
  enabled: true
correction:
  enabled: false
update:
  interval_frames: 150
