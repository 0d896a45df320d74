"""emts: Expert-guided Motion-encoding Tree Search for autonomous driving."""

from emts._version import __version__

# Importing emts registers the Gymnasium ids emts/highway-v0, emts/roundabout-v0,
# emts/intersection-v0 (MetaDrive itself is imported only when an env is created).
from emts.envs import register_envs as _register_envs

_register_envs()

__all__ = ["__version__", "load_agent"]


def __getattr__(name: str):
    # emts.load_agent without importing torch at ``import emts`` (the CLI's --help stays instant)
    if name == "load_agent":
        from emts.api import load_agent

        return load_agent
    raise AttributeError(f"module 'emts' has no attribute {name!r}")
