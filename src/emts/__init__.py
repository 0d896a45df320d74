"""emts: Expert-guided Motion-encoding Tree Search for autonomous driving."""

from emts._version import __version__

# Importing emts registers the Gymnasium ids emts/highway-v0, emts/roundabout-v0,
# emts/intersection-v0 (MetaDrive itself is imported only when an env is created).
from emts.envs import register_envs as _register_envs

_register_envs()

__all__ = ["__version__"]
