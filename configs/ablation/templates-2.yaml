# Ablation (paper Table 5): 2 templates (1 static + 1 dynamic), concat fusion.
name: tsiamtpn-t2
fusion: {kind: concat, num_templates: 2}
