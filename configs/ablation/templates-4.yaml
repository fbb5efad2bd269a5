# Ablation (paper Table 5): 4 templates (1 static + 3 dynamic), concat fusion.
name: tsiamtpn-t4
fusion: {kind: concat, num_templates: 4}
