# SiamTPN baseline (spec §3–§5): plain PA cross blocks, self1 reused, qkv bias, xcorr fusion of one
# template, 2-way softmax head. 6,171,854 parameters (1,929,216 of them in the unused self2/self3).
name: siamtpn
backbone: {name: shufflenet_v2, pretrained: null, frozen_bn: true}
tpn: {blocks: 2, mpa_cross: false, reuse_self1: true, qkv_bias: true}
fusion: {kind: xcorr, num_templates: 1}
head: {cls_out: 2}
