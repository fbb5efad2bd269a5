# SiamTPN baseline behaviour (spec §8.1): no smoothing, no correction, no template update. Use it
# with the SiamTPN network (configs/siamtpn.yaml: xcorr fusion, 2-way softmax, one template).
base: default
smoothing:
  enabled: false
correction:
  enabled: false
update:
  enabled: false
