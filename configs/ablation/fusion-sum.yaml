# Ablation (paper Table 7): sum fusion of the 5 template features instead of channel concat.
name: tsiamtpn-sum
fusion: {kind: sum, num_templates: 5}
