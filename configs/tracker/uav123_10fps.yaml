# UAV123@10fps (spec §8.2 table: U = 50, switches "s").
base: default
smoothing:
  enabled: true
correction:
  enabled: false
update:
  interval_frames: 50
