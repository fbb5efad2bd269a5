# Ablation (paper Table 7): tokens fusion of the 5 template features instead of channel concat.
name: tsiamtpn-tokens
fusion: {kind: tokens, num_templates: 5}
