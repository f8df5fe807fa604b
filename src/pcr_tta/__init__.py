"""pcr-tta: test-time adaptation (Point-TTA) for learned point cloud registration."""

from .types import GroundTruthAccessError, RegistrationPair, RegistrationResult
from .protocol import RegistrationModel

__version__ = "0.1.0.dev0"
