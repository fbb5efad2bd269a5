# UAVTrack112L (spec §8.2 table: U = 150, switches "sc").
base: default
smoothing:
  enabled: true
correction:
  enabled: true
update:
  interval_frames: 150
