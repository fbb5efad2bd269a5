# Ablation (paper Table 7): mean fusion of the 5 template features instead of channel concat.
name: tsiamtpn-mean
fusion: {kind: mean, num_templates: 5}
