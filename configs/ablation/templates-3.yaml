# Ablation (paper Table 5): 3 templates (1 static + 2 dynamic), concat fusion.
name: tsiamtpn-t3
fusion: {kind: concat, num_templates: 3}
