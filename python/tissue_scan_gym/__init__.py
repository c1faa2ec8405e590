"""Gymnasium environment ``TissueScan-v0``: the MACT tissue-scanning task over gRPC.

Importing the package registers the environment (gymnasium 1.x has no plugin entry points)::

    import gymnasium as gym
    import tissue_scan_gym
    env = gym.make("TissueScan-v0", task="raster")
"""
import gymnasium

from .env import TissueScanConnectionError, TissueScanEnv, TissueScanError

__all__ = ["TissueScanEnv", "TissueScanError", "TissueScanConnectionError"]

# 150 steps is the longest default episode (raster); the server itself truncates contour
# episodes at 100, so the time limit never cuts an episode short.
gymnasium.register(id="TissueScan-v0", entry_point="tissue_scan_gym.env:TissueScanEnv", max_episode_steps=150)
