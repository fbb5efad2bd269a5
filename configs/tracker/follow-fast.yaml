# `follow` at 64/256 px crops instead of 80/320: the same weights, ~0.65× the per-frame time, for
# companions where capture-to-setpoint latency matters more than box accuracy. With the shipped
# tsiamtpn-mnv2-local-v2 weights (trained at 80/320) it scored 36.3 AUC / 60.8 P@20 on the dev clips
# against 41.1 / 57.2 for `follow`, and 25.7 vs 36.2 AUC on the held-out training sequences
# (BENCHMARKS.md): the centre is as good, the box size less so.
base: follow
network:
  template_size: 64
  search_size: 256
