"""``python -m control > configs/control.yaml``: print the control defaults as commented YAML."""

from control.config import defaults_yaml

print(defaults_yaml(), end="")
