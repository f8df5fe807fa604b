"""Specification of pair collation and the NPZ pair format."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pcr_tta.data.dataset import PairFileError, collate_pairs, load_pair_npz, save_pair_npz
from pcr_tta.types import RegistrationPair


def _pair(n: int = 10, m: int = 12, gt: bool = True) -> RegistrationPair:
    g = torch.Generator().manual_seed(0)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    return RegistrationPair(
        source=torch.rand(n, 3, generator=g),
        target=torch.rand(m, 3, generator=g),
        T_target_source=T if gt else None,
        meta={"name": "p", "overlap": 0.5, "seed": 3, "tags": [1, 2]},
    )


def _write(path, **arrays) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


GOOD = dict(source=np.zeros((4, 3), np.float32), target=np.ones((5, 3), np.float32),
            T_target_source=np.eye(4), meta=np.array(json.dumps({"name": "x"})))


class TestCollatePairs:
    def test_keeps_ragged_pairs_as_a_list(self):
        batch = [_pair(5, 7), _pair(9, 3)]
        out = collate_pairs(batch)
        assert isinstance(out, list) and out is not batch and len(out) == 2
        assert out[0] is batch[0] and out[1].source.shape == (9, 3)

    def test_rejects_non_pairs(self):
        with pytest.raises(TypeError, match="index 1"):
            collate_pairs([_pair(), torch.zeros(3, 3)])  # type: ignore[list-item]


class TestSavePairNpz:
    def test_round_trip_keeps_dtypes_values_and_meta(self, tmp_path):
        p = _pair()
        path = save_pair_npz(p, tmp_path / "sub" / "a.npz")
        assert path.is_file()
        assert not list(path.parent.glob(".*tmp"))  # the temporary file was renamed away
        q = load_pair_npz(path)
        assert q.source.dtype == torch.float32 and q.T_target_source.dtype == torch.float64
        assert torch.equal(p.source, q.source) and torch.equal(p.target, q.target)
        assert torch.equal(p.T_target_source, q.T_target_source) and q.meta == p.meta

    def test_float64_clouds_are_stored_as_float32(self, tmp_path):
        p = _pair()
        p.source = p.source.double()
        q = load_pair_npz(save_pair_npz(p, tmp_path / "a.npz"))
        assert q.source.dtype == torch.float32
        torch.testing.assert_close(q.source, p.source.float())

    def test_missing_ground_truth_round_trips_as_none(self, tmp_path):
        q = load_pair_npz(save_pair_npz(_pair(gt=False), tmp_path / "a.npz"))
        assert q.T_target_source is None

    def test_numpy_meta_values_are_serialised(self, tmp_path):
        p = _pair()
        p.meta = {"overlap": np.float32(0.25), "size": (1, 2), "v": np.arange(2)}
        assert load_pair_npz(save_pair_npz(p, tmp_path / "a.npz")).meta == {"overlap": 0.25, "size": [1, 2],
                                                                               "v": [0, 1]}


class TestLoadPairNpz:
    def test_reads_a_hand_written_file(self, tmp_path):
        _write(tmp_path / "ok.npz", **GOOD)
        q = load_pair_npz(tmp_path / "ok.npz")
        assert q.source.shape == (4, 3) and q.target.shape == (5, 3) and q.meta == {"name": "x"}

    @pytest.mark.parametrize("drop", ["source", "target"])
    def test_missing_key_names_the_file_and_key(self, tmp_path, drop):
        arrays = {k: v for k, v in GOOD.items() if k != drop}
        path = tmp_path / f"no-{drop}.npz"
        _write(path, **arrays)
        with pytest.raises(PairFileError, match=rf"no-{drop}\.npz.*missing array '{drop}'"):
            load_pair_npz(path)

    @pytest.mark.parametrize(
        "key, value, match",
        [
            ("source", np.zeros((3, 4), np.float32), r"'source' must have shape \(N, 3\)"),
            ("target", np.zeros((0, 3), np.float32), "'target' is empty"),
            ("source", np.zeros((4, 3), np.int64), "floating point"),
            ("T_target_source", np.eye(3), r"'T_target_source' must have shape \(4, 4\)"),
            ("T_target_source", np.zeros((4, 4)), "last row"),
            ("meta", np.array("{not json"), "'meta' is not valid JSON"),
            ("meta", np.array("[1, 2]"), "JSON object"),
            ("meta", np.array([1.0, 2.0]), "'meta' must be a JSON string"),
            ("T_target_source", np.diag([2.0, 2.0, 2.0, 1.0]), "not orthonormal"),
            ("T_target_source", np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
            ("T_target_source", np.array([["1"] * 4] * 4), "must be numeric"),
        ],
    )
    def test_bad_arrays_name_the_file(self, tmp_path, key, value, match):
        path = tmp_path / "bad.npz"
        _write(path, **{**GOOD, key: value})
        with pytest.raises(PairFileError, match=match) as info:
            load_pair_npz(path)
        assert str(path) in str(info.value)

    @pytest.mark.parametrize("key", ["source", "T_target_source"])
    def test_nan_names_the_file(self, tmp_path, key):
        bad = GOOD[key].copy()
        bad[0, 0] = np.nan
        path = tmp_path / "nan.npz"
        _write(path, **{**GOOD, key: bad})
        with pytest.raises(PairFileError, match=rf"nan\.npz.*'{key}' contains NaN"):
            load_pair_npz(path)

    def test_garbage_and_truncated_files_name_the_file(self, tmp_path):
        garbage = tmp_path / "garbage.npz"
        garbage.write_bytes(b"\x00" * 64)
        with pytest.raises(PairFileError, match="garbage.npz"):
            load_pair_npz(garbage)
        good = save_pair_npz(_pair(200, 200), tmp_path / "good.npz")
        truncated = tmp_path / "truncated.npz"
        truncated.write_bytes(good.read_bytes()[:-300])
        with pytest.raises(PairFileError, match="truncated.npz"):
            load_pair_npz(truncated)

    def test_missing_file(self, tmp_path):
        with pytest.raises(PairFileError, match="nope.npz: no such pair file"):
            load_pair_npz(tmp_path / "nope.npz")

    def test_is_a_value_error(self):
        assert issubclass(PairFileError, ValueError)
