# T-SiamTPN, the default model (spec §1–§6): ShuffleNetV2 1.0×, 2 TPN blocks with MPA cross blocks,
# concat fusion of 5 templates (K/V = 25 tokens × 960), 1-logit head. 7,338,162 parameters.
name: tsiamtpn
dim: 192              # C', token width of TPN, fusion and head input
heads: 6              # attention heads (head dim 32)
ffn_ratio: 4          # FFN hidden = ffn_ratio × dim
mpa_form: hift        # hift: x + γ(z⊙w)⊙x (authors' code) | paper: x + γ(z⊙w) (eq. 6)
template_size: 80     # template crop side (px), factor 1.5
search_size: 320      # search crop side (px), factor 5
template_factor: 1.5
search_factor: 5.0
backbone:
  name: shufflenet_v2 # shufflenet_v2 | mobilenet_v2
  pretrained: null    # null | path to a torchvision ImageNet checkpoint | imagenet (mobilenet_v2 only)
  frozen_bn: true     # FrozenBatchNorm2d (the strided first unit of each ShuffleNet stage keeps BN)
tpn:
  blocks: 2           # TPN iterations
  mpa_cross: true     # MPA modulation in the cross blocks (false = plain PA, SiamTPN)
  reuse_self1: false  # true = SiamTPN's forward (self1 applied three times)
  qkv_bias: false     # bias on q and kv projections (SiamTPN: true)
  self_ratio: 2       # pooling ratio R of the self blocks on P3
  p2_ratio: 4         # R of the cross block to P2
  p4_ratio: 1         # R of the cross block to P4
fusion:
  kind: concat        # concat | mean | sum | tokens | xcorr
  num_templates: 5    # 1 static + 4 dynamic
head:
  cls_out: 1          # 1 = sigmoid logit (T-SiamTPN), 2 = softmax (SiamTPN)
  hidden: 96
