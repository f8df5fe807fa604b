"""Native registration models (the reference model; full backbones live in pcr_tta.backbones)."""

from .reference import ConsistencyRejector, EdgeEncoder, ReferenceConfig, ReferenceModel

__all__ = ["ConsistencyRejector", "EdgeEncoder", "ReferenceConfig", "ReferenceModel"]
