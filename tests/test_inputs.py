"""The clouds a caller passes, made into the model's tensors, and the result made back (pcr_tta._inputs)."""

import warnings

import numpy as np
import pytest
import torch
from helpers import surface_pair, tiny_model

from pcr_tta import TTAWrapper
from pcr_tta._inputs import RECENTRE_BEYOND_M, InputFrame, SparseCloudWarning, model_inputs, warn_if_sparse
from pcr_tta.geometry import random_transform
from pcr_tta.types import RegistrationResult

UTM = torch.tensor([5.0e5, 4.2e6, 100.0], dtype=torch.float64)


def _result(T: torch.Tensor, points: torch.Tensor | None = None) -> RegistrationResult:
    return RegistrationResult(transform=T, correspondences=torch.zeros(0, 2, dtype=torch.long),
                              inlier_logits=torch.zeros(0), source_points=points, target_points=points)


def test_restore_maps_the_callers_source_onto_the_callers_target():
    """If T maps x - o to y - o, the restored T' maps x to y: t' = t + o - R o, computed in float64."""
    g = torch.Generator().manual_seed(0)
    T = random_transform(generator=g, max_angle_deg=40.0, max_translation=2.0).double()
    x = torch.rand(50, 3, generator=g, dtype=torch.float64) + UTM
    frame = InputFrame(torch.float64, UTM)
    out = frame.restore(_result(T.float(), (x - UTM).float()))
    y = (x - UTM) @ T.float().double()[:3, :3].T + T.float().double()[:3, 3] + UTM
    assert out.transform.dtype == torch.float64
    torch.testing.assert_close(x @ out.transform[:3, :3].T + out.transform[:3, 3], y, atol=1e-6, rtol=0)
    torch.testing.assert_close(out.source_points, x, atol=1e-6, rtol=0)  # the points come back to the caller's frame


def test_far_float64_clouds_get_a_common_offset_on_the_voxel_grid():
    src = torch.rand(100, 3, dtype=torch.float64) * 10 + UTM
    tgt = torch.rand(80, 3, dtype=torch.float64) * 10 + UTM
    s, t, frame = model_inputs(src, tgt, torch.float32, torch.device("cpu"), 0.3)
    assert s.dtype == t.dtype == torch.float32 and float(s.abs().max()) < 50 and float(t.abs().max()) < 50
    assert frame.dtype == torch.float64 and frame.offset is not None
    steps = frame.offset / 0.3
    torch.testing.assert_close(steps, steps.round(), atol=1e-6, rtol=0)  # whole voxels: the same voxel grid
    torch.testing.assert_close(s.double() + frame.offset, src, atol=1e-3, rtol=0)
    torch.testing.assert_close(t.double() + frame.offset, tgt, atol=1e-3, rtol=0)


def test_near_clouds_and_float32_clouds_are_not_moved():
    near = torch.rand(30, 3, dtype=torch.float64) * RECENTRE_BEYOND_M * 0.5
    assert model_inputs(near, near, torch.float32, None, 0.05)[2].offset is None
    far32 = (torch.rand(30, 3, dtype=torch.float64) + UTM / 100).float()  # float32 precision is already gone
    s, _, frame = model_inputs(far32, far32, torch.float32, None, 0.05)
    assert frame == InputFrame(torch.float32) and torch.equal(s, far32)


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.uint16, np.bool_])
def test_integer_and_bool_clouds_are_refused(dtype):
    with pytest.raises(TypeError, match=r"floating-point coordinates in metres.*millimetres"):
        model_inputs(np.ones((10, 3), dtype=dtype), np.ones((10, 3), np.float32), torch.float32, None, 0.05)
    with pytest.raises(TypeError, match="floating-point"):
        model_inputs(torch.ones(10, 3, dtype=torch.int64), torch.ones(10, 3), torch.float32, None, 0.05)


def test_big_endian_and_read_only_arrays_are_read_without_torch_errors_or_warnings():
    a = np.random.default_rng(0).random((20, 3)).astype(">f4")
    ro = np.random.default_rng(1).random((20, 3)).astype(np.float32)
    ro.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s, t, frame = model_inputs(a, ro, torch.float32, None, 0.05)
    np.testing.assert_array_equal(s.numpy(), a.astype(np.float32))
    np.testing.assert_array_equal(t.numpy(), ro)
    assert frame.dtype == torch.float32


def test_clouds_on_another_device_than_the_model_are_named():
    with pytest.raises(ValueError, match=r"model is on meta; move them with \.to\('meta'\)"):
        model_inputs(torch.rand(10, 3), torch.rand(10, 3), torch.float32, torch.device("meta"), 0.05)


def test_sparse_clouds_warn_once_and_dense_ones_do_not():
    g = torch.stack(torch.meshgrid(*[torch.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_if_sparse(_result(torch.eye(4), g), 0.05)  # one voxel apart: fine
        warn_if_sparse(_result(torch.eye(4), g * 1000), None)  # no voxel size: nothing to compare with
        warn_if_sparse(_result(torch.eye(4), g[:1] * 1000), 0.05)  # one point has no spacing
    with pytest.warns(SparseCloudWarning, match=r"1000 voxels of the model's 0.05 m.*Millimetres") as record:
        warn_if_sparse(_result(torch.eye(4), g * 1000), 0.05)
    assert len(record) == 1


def test_the_wrapper_registers_far_float64_clouds_in_the_model_frame_and_returns_them_in_the_callers():
    """Wiring: register(far float64 clouds) is register(the model-frame clouds) restored by the offset."""
    pair = surface_pair(0)
    w = TTAWrapper(tiny_model(), steps=0)
    src, tgt = pair.source.double() + UTM, pair.target.double() + UTM
    s, t, frame = model_inputs(src, tgt, torch.float32, torch.device("cpu"), None)
    inner = w.register(s, t)
    out = w.register(src, tgt)
    expected = frame.restore(inner).transform
    assert out.transform.dtype == torch.float64
    torch.testing.assert_close(out.transform, expected, atol=0, rtol=0)
    # and tiny_model's TTA path restores the same way
    assert TTAWrapper(tiny_model(), steps=1)(src, tgt).transform.dtype == torch.float64


def test_a_shipped_model_registers_3dmatch_moved_to_utm_coordinates(shared_data):
    from pcr_tta import pretrained
    from pcr_tta.zoo import available

    if "pointdsc-indoor" not in available():
        pytest.skip("no shipped weights")
    folder = shared_data / "pairs" / "3dmatch_redkitchen"
    pair_dir = sorted(p for p in folder.iterdir() if p.is_dir())[0]
    s = np.load(pair_dir / "source.npy")[::8].astype(np.float64)
    t = np.load(pair_dir / "target.npy")[::8].astype(np.float64)
    G = np.load(pair_dir / "T_gt.npy")
    w = pretrained("pointdsc-indoor", steps=0)
    off = UTM.numpy()
    T = w.register(s + off, t + off).transform.numpy()
    # point error in the caller's frame: where the estimate and the ground truth put the source points
    moved = (s + off) @ T[:3, :3].T + T[:3, 3]
    truth = s @ G[:3, :3].T + G[:3, 3] + off
    assert np.linalg.norm(moved - truth, axis=1).mean() < 0.10
