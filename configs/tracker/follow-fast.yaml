# `follow` at 64/256 px crops instead of 80/320: the same weights, ~0.65× the per-frame time, for
# companions where capture-to-setpoint latency matters more than box accuracy. With the shipped
# tsiamtpn-mnv2-local-v2 weights it scored 34.4 AUC / 57.1 P@20 on the dev clips against 39.7 / 55.8
# for `follow` at the same settings (BENCHMARKS.md): the centre is as good, the box size less so.
base: follow
network:
  template_size: 64
  search_size: 256
