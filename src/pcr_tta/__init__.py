"""pcr-tta: test-time adaptation (Point-TTA) for learned point cloud registration.

Conventions: points are ``(N, 3)`` rows in metres; transforms are 4x4 homogeneous matrices, column convention
``y = R x + t``, mapping the source cloud into the target frame (``T_target_source``).
"""

from .auxiliary import (
    BYOL,
    AuxContext,
    AuxiliaryTask,
    CorrespondenceClassification,
    LossBalancer,
    Reconstruction,
    available_tasks,
    build_task,
    register_task,
)
from ._inputs import SparseCloudWarning
from .functional import InnerLoopConfig, InnerLoopResult, NonFiniteLossError, call_method, inner_loop
from .geometry import (
    InsufficientPointsError,
    ProcrustesResult,
    apply_transform,
    compose_transforms,
    inverse_transform,
    make_transform,
    random_rotation,
    random_transform,
    random_translation,
    weighted_procrustes,
)
from .matching import match_features
from .metrics import INDOOR, OUTDOOR, RecallThresholds, registration_recall, rotation_error, translation_error
from .models.reference import ReferenceConfig, ReferenceModel
from .multiway import (MultiwayEdge, MultiwayResult, Trajectory, TrajectoryError, absolute_trajectory_error,
                       multiway_register, synthetic_trajectory)
from .protocol import RegistrationModel, inlier_labels
from .rotation_search import RotationSearch, RotationSearchDiagnostics
from .runtime import tune_malloc
from .trainer import MetaAuxTrainer, TrainerConfig
from .types import GroundTruthAccessError, RegistrationPair, RegistrationResult
from .wrapper import DEFAULT_AUX_TASKS, Adaptation, TTADiagnostics, TTAWrapper
from .zoo import pretrained

__version__ = "0.2.0.dev0"

__all__ = [
    "Adaptation",
    "AuxContext",
    "AuxiliaryTask",
    "BYOL",
    "CorrespondenceClassification",
    "DEFAULT_AUX_TASKS",
    "GroundTruthAccessError",
    "INDOOR",
    "InnerLoopConfig",
    "InnerLoopResult",
    "InsufficientPointsError",
    "LossBalancer",
    "MetaAuxTrainer",
    "MultiwayEdge",
    "MultiwayResult",
    "NonFiniteLossError",
    "OUTDOOR",
    "ProcrustesResult",
    "RecallThresholds",
    "Reconstruction",
    "ReferenceConfig",
    "ReferenceModel",
    "RegistrationModel",
    "RegistrationPair",
    "RegistrationResult",
    "RotationSearch",
    "RotationSearchDiagnostics",
    "SparseCloudWarning",
    "TTADiagnostics",
    "TTAWrapper",
    "TrainerConfig",
    "Trajectory",
    "TrajectoryError",
    "__version__",
    "absolute_trajectory_error",
    "apply_transform",
    "available_tasks",
    "build_task",
    "call_method",
    "compose_transforms",
    "inlier_labels",
    "inner_loop",
    "inverse_transform",
    "make_transform",
    "match_features",
    "multiway_register",
    "pretrained",
    "random_rotation",
    "random_transform",
    "random_translation",
    "register_task",
    "registration_recall",
    "rotation_error",
    "synthetic_trajectory",
    "translation_error",
    "tune_malloc",
    "weighted_procrustes",
]
