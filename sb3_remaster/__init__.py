import os

from sb3_remaster import envs  # noqa: F401  (registers SequentialTargets-v0)
from sb3_remaster.common.buffers import SequenceReplayBuffer
from sb3_remaster.remaster import MtsrnnPolicy, ReMASTER, ReMASTERPolicy

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = ["MtsrnnPolicy", "ReMASTER", "ReMASTERPolicy", "SequenceReplayBuffer", "__version__"]
