# OTB100 (spec §8.2 table: U = 150, no switches listed, so the reference code's defaults apply:
# smoothing on, correction off).
base: default
update:
  interval_frames: 150
