"""laa-rl: learning to estimate a dynamic system from measurements received over a network.

The module map (the layers, whose imports point one way), the data flow and where each
thing lives are in ``docs/architecture.md``.
"""

__version__ = "0.1.0"
