# Ablation: MPA in the paper's eq. (6) form x + γ(z⊙w), without the trailing ⊙x of the authors' code.
name: tsiamtpn-paper-mpa
mpa_form: paper
