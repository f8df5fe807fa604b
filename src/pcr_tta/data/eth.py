"""ETH laser-scan registration benchmark reader (the PerfectMatch / PointDSC / Predator evaluation layout).

Layout::

    root/<scene>/Hokuyo_<k>.ply      # or PointCloud<k>.ply / cloud_bin_<k>.ply (also .npz / .npy / .pth)
    root/<scene>/gt.log              # 3DMatch log format; or gt_root/<scene>/gt.log
    root/<scene>/gt.info             # optional

with ``<scene>`` one of :data:`ETH_SCENES`. ``gt.log`` is read exactly as for 3DMatch: a record ``i j n`` maps
fragment ``j`` into fragment ``i``'s frame, so source = ``j``, target = ``i``, ``T_target_source`` = the matrix.
No ETH sample is available to this project, so this direction is an assumption (the logs use the 3DMatch
format, hence presumably its convention), not a property checked on ETH scans here; check one pair of your copy
(e.g. nearest-neighbour residuals as in the tests) and pass ``invert_gt=True`` if it is stored the other way.
"""

from __future__ import annotations

from typing import Sequence

from ..io import PathLike
from .preprocessing import DEFAULT_VOXEL_SIZE
from .threedmatch import _GtLogPairs

__all__ = ["ETH_SCENES", "ETHPairs"]

#: The four ETH scenes of the PerfectMatch benchmark.
ETH_SCENES = ("gazebo_summer", "gazebo_winter", "wood_summer", "wood_autumn")


class ETHPairs(_GtLogPairs):
    """ETH benchmark pairs as :class:`~pcr_tta.types.RegistrationPair` (outdoor/park laser scans, metres).

    Items and ``meta`` are as for :class:`~pcr_tta.data.threedmatch.ThreeDMatchPairs` (``dataset`` is ``"ETH"``,
    ``name`` ``"<scene>/<j>_to_<i>"``).

    Args:
        root: folder holding the scene folders.
        scenes: scene names; ``None`` = every folder under ``root`` with fragments and a ``gt.log`` (for the
            full benchmark these are :data:`ETH_SCENES`).
        voxel_size: voxel edge (metres) for both clouds; default 5 cm (``DEFAULT_VOXEL_SIZE["indoor"]``, the
            3DMatch setting that models trained there are evaluated with); ``None`` keeps raw scans.
        gt_root: folder with ``<scene>/gt.log`` when the logs live apart from the scans.
        invert_gt: use the inverse of each ``gt.log`` matrix (for copies stored the other way round).
        max_points: cap on points per cloud after voxelisation (random subset, reproducible from ``seed``).
        trusted: allow ``.pth`` scans (pickles).
        drop_nonfinite: drop NaN/inf points instead of raising.
        seed: seed for the ``max_points`` subsets.

    Raises:
        FileNotFoundError: missing root, scene, ``gt.log`` or a scan a ``gt.log`` refers to.
        PointCloudFormatError: malformed ``gt.log``/``gt.info`` (on construction) or scan (on access).
    """

    dataset_name = "ETH"
    fragment_patterns = ("Hokuyo_{k}", "PointCloud{k}", "cloud_bin_{k}")

    def __init__(
        self,
        root: PathLike,
        scenes: Sequence[str] | None = None,
        voxel_size: float | None = DEFAULT_VOXEL_SIZE["indoor"],
        *,
        gt_root: PathLike | None = None,
        invert_gt: bool = False,
        max_points: int | None = None,
        trusted: bool = False,
        drop_nonfinite: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__(root, scenes, voxel_size, max_points, seed, gt_root, trusted, drop_nonfinite, invert_gt)
