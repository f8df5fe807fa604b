"""Self-supervised auxiliary tasks that share the registration model's encoder (Point-TTA, Sec. 3)."""

from .balancing import LossBalancer
from .base import AuxContext, AuxiliaryTask, available_tasks, build_task, register_task
from .byol import BYOL, ViewAugmentation, normalized_mse
from .correspondence import CorrespondenceClassification
from .encodings import EncodingCache, cache_level
from .entropy import InlierEntropy, binary_entropy_with_logits
from .reconstruction import Reconstruction

__all__ = [
    "AuxContext",
    "AuxiliaryTask",
    "BYOL",
    "CorrespondenceClassification",
    "EncodingCache",
    "InlierEntropy",
    "LossBalancer",
    "Reconstruction",
    "ViewAugmentation",
    "available_tasks",
    "binary_entropy_with_logits",
    "build_task",
    "cache_level",
    "normalized_mse",
    "register_task",
]
