"""TwinLoop: simulation-in-the-loop digital twins for online multi-agent RL in vehicular edge computing."""

__version__ = "0.1.0"
