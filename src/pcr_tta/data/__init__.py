"""Data: synthetic domain-shift pairs, real benchmark readers, NPZ pair files and preprocessing.

Names are imported lazily (Open3D is only loaded when the synthetic generator is used).
"""

from __future__ import annotations

from pcr_tta._lazy import lazy_exports

_LOCATIONS = {
    "DOMAINS": ".synthetic",
    "DomainConfig": ".synthetic",
    "SyntheticPairs": ".synthetic",
    "make_pair": ".synthetic",
    "shift": ".synthetic",
    "get_domain": ".synthetic",
    "PairFileError": ".dataset",
    "collate_pairs": ".dataset",
    "load_pair_npz": ".dataset",
    "save_pair_npz": ".dataset",
    "ThreeDMatchPairs": ".threedmatch",
    "read_gt_log": ".threedmatch",
    "read_gt_info": ".threedmatch",
    "THREEDMATCH_TEST_SCENES": ".threedmatch",
    "KITTIPairs": ".kitti",
    "KITTI_TEST_SEQUENCES": ".kitti",
    "ETHPairs": ".eth",
    "ETH_SCENES": ".eth",
    "FolderPairs": ".folder",
    "voxel_downsample": ".preprocessing",
    "DEFAULT_VOXEL_SIZE": ".preprocessing",
}

__all__ = sorted(_LOCATIONS)

__getattr__, __dir__ = lazy_exports(__name__, _LOCATIONS)
