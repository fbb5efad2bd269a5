# `follow` with the crops the network was trained on (search 5× the target at 320 px, template
# 80 px): more context for fast or erratic targets, ~1.4× the tracker time of `follow`
# (capture-to-setpoint p95 68 ms on 2 cores against 31–59 ms, BENCHMARKS.md). The daemon's
# preset until 2026-12-13 (the hanning factor 0.1 was chosen for it on the held-out sequences).
base: follow
network:
  template_size: 80
  search_size: 320
crops:
  search_factor: 5.0
hanning_factor: 0.1
