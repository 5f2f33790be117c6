"""vkd_env: pixel environments (``vkd/CartPolePixels-v0``, ``vkd/AcrobotPixels-v0``), their fast
faithful renderer, and the ``env_node`` that serves them over ROS 2.

Importing the package registers the gymnasium ids.
"""
from vkd_env.envs import ENV_IDS, THRESHOLDS, FrameStack, PixelEnv, make, register

__all__ = ["ENV_IDS", "THRESHOLDS", "FrameStack", "PixelEnv", "make", "register"]
__version__ = "0.1.0"

register()
