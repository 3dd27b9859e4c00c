"""The policies (MPD and its baselines). The names live here, light to import (the command line's choices);
their classes and `make_policy` are in `registry.py`."""

POLICY_NAMES = ("mpd", "beso", "dp_t", "dp_c")
PRESETS = ("paper", "cpu", "tiny")  # profiles of presets/policies.yaml
