from sb3_remaster.remaster.policies import MtsrnnPolicy, ReMASTERPolicy
from sb3_remaster.remaster.remaster import NonFiniteLossError, ReMASTER

__all__ = ["MtsrnnPolicy", "NonFiniteLossError", "ReMASTER", "ReMASTERPolicy"]
