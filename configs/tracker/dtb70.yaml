# DTB70 (spec §8.2 table: U = 25, switches "sc").
base: default
smoothing:
  enabled: true
correction:
  enabled: true
update:
  interval_frames: 25
