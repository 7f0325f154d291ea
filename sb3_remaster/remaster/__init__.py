from sb3_remaster.remaster.policies import MtsrnnPolicy, ReMASTERPolicy
from sb3_remaster.remaster.remaster import ReMASTER

__all__ = ["MtsrnnPolicy", "ReMASTER", "ReMASTERPolicy"]
