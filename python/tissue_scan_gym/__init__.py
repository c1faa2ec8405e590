"""Gymnasium environment ``TissueScan-v0``: the MACT tissue-scanning task, simulated in this
process (the native extension, the default) or by a TissueScan gRPC server (``address=``).

Importing the package registers the environment (gymnasium 1.x has no plugin entry points)::

    import gymnasium as gym
    import tissue_scan_gym
    env = gym.make("TissueScan-v0", task="raster")
    envs = gym.make_vec("TissueScan-v0", num_envs=8, vectorization_mode="vector_entry_point")

The vector entry point is ``TissueScanVectorEnv``: all environments step together on parallel
threads (in this process, or on the server with one RPC), with EnvPool-style ``send``/``recv``.
``TissueScanEnvPool`` is EnvPool's asynchronous execution in this process: ``recv()`` returns
the first ``batch_size`` environments to finish, with their ids, and ``send(actions, env_id)``
steps those again.
"""
import gymnasium

from .backend import TissueScanConnectionError, TissueScanError
from .env import TissueScanEnv
from .vector import TissueScanEnvPool, TissueScanVectorEnv

__all__ = ["TissueScanEnv", "TissueScanVectorEnv", "TissueScanEnvPool", "TissueScanError", "TissueScanConnectionError"]

# 150 steps is the longest default episode (raster); the server itself truncates contour
# episodes at 100, so the time limit never cuts an episode short.
gymnasium.register(
    id="TissueScan-v0",
    entry_point="tissue_scan_gym.env:TissueScanEnv",
    vector_entry_point="tissue_scan_gym.vector:TissueScanVectorEnv",
    max_episode_steps=150,
)
