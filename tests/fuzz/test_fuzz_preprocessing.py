"""Fuzz ``pcr_tta.data.voxel_downsample``: exactly one kept point per occupied voxel, whatever the coordinates.

Voxels are recomputed here with exact Python integers (``floor(p / voxel_size)`` in the input dtype, then
``int``), so coordinates whose voxel indices or packed keys overflow int64 are judged correctly: the library must
either keep one point per distinct voxel or refuse the cloud with a clear error; silently merging voxels is a leak.
"""

from __future__ import annotations

from typing import Any

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzz._oracle import FUZZ, Outcome, check, classify

COORDS = (0.0, 0.01, -0.01, 0.5, 1.0, -1.0, 3.3, 1e3, -1e3, 1e6, -1e6, 1e9, 1e12, 1e15, -1e15, 1e17, 4.7e17,
          1e18, -1e18, 1e30)

cloud_rows = st.lists(st.tuples(*[st.sampled_from(COORDS)] * 3), min_size=1, max_size=12)
voxel_sizes = st.sampled_from([1e-3, 0.05, 1.0, 7.5])
dtypes = st.sampled_from(["float64", "float32"])


def _voxels(points: torch.Tensor, voxel_size: float) -> list[tuple[int, int, int]]:
    cells = torch.floor(points / voxel_size)
    return [tuple(int(v) for v in row) for row in cells.tolist()]


def run_voxel_downsample(rows: list[tuple[float, float, float]], voxel_size: float, dtype: str) -> Outcome:
    from pcr_tta.data import voxel_downsample

    points = torch.tensor(rows, dtype=getattr(torch, dtype))
    want = _voxels(points, voxel_size)

    def check_result(result: Any) -> str | None:
        kept, index = result
        if not torch.equal(kept, points[index]):
            return "returned points are not points[index]"
        got = [want[i] for i in index.tolist()]
        if len(set(got)) != len(got):
            return f"kept two points of one voxel: {got}"
        if set(got) != set(want):
            return f"{len(set(want))} occupied voxels but {len(got)} points kept (voxels merged)"
        return None

    return classify(lambda: voxel_downsample(points, voxel_size, return_index=True), check_result=check_result,
                    mention=("points", "voxel", "coordinates"))


@settings(FUZZ, max_examples=80)
@given(cloud_rows, voxel_sizes, dtypes)
def test_voxel_downsample_one_point_per_voxel(rows, voxel_size, dtype):
    """One kept point per occupied voxel, even where voxel indices overflow int64."""
    check(run_voxel_downsample(rows, voxel_size, dtype))


ENTRY_POINTS = {
    "data.voxel_downsample": ((cloud_rows, voxel_sizes, dtypes), run_voxel_downsample, 80),
}
