"""Names used by the command line before any heavy import (no torch here)."""

from emts.envs.config import SCENARIOS

ALGOS = ("emts", "muzero", "smz-discrete", "smz-continuous", "efficient-imitate")
TRAIN_SCENARIOS = SCENARIOS + ("toy",)
