"""Cons-DecAF core: formations, metrics, local observations, networks, policies, CLI.

Imports only torch/numpy/scipy. Training, the simulator and the bridge live in their own
top-level packages (``training``, ``sitl_sim``, ``bridge``).
"""

__version__ = "0.1.0"
