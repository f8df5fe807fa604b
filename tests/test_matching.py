"""Specification of feature matching: mutual / one-way / bidirectional nearest neighbours, ratio test, cap."""

import pytest
import torch

from pcr_tta.matching import bidirectional_nearest_neighbors, match_features, nearest_neighbors


def feats():
    g = torch.Generator().manual_seed(0)
    f = torch.randn(50, 8, generator=g)
    perm = torch.randperm(50, generator=g)
    return f, f[perm] + 0.01 * torch.randn(50, 8, generator=g), perm


class TestNearestNeighbors:
    def test_chunking_does_not_change_results(self):
        a, b, _ = feats()
        i1, d1 = nearest_neighbors(a, b, chunk=7)
        i2, d2 = nearest_neighbors(a, b)
        assert torch.equal(i1, i2) and torch.allclose(d1, d2, atol=1e-6)

    # 255 / 256 / 257: either side of the two-stage argmax (groups of 128 columns, the last one padded)
    @pytest.mark.parametrize("m", [5, 255, 256, 257, 3000, 40000])  # 40000 reference rows: blocks of 32 query rows
    def test_descriptor_form_equals_brute_force(self, m):
        """``exact=False`` (matrix-product scores, blocked) picks the brute-force neighbours of unit-norm
        descriptors and returns their exact distances."""
        g = torch.Generator().manual_seed(3)
        a = torch.nn.functional.normalize(torch.randn(150, 32, generator=g), dim=1)
        b = torch.nn.functional.normalize(torch.randn(m, 32, generator=g), dim=1)
        i, d = nearest_neighbors(a, b, exact=False)
        ref = torch.cdist(a.double(), b.double())
        assert i.dtype == torch.int64 and i.shape == (150,) and d.shape == (150,)
        assert torch.equal(i, ref.argmin(dim=1))
        assert torch.allclose(d.double(), ref.min(dim=1).values, atol=1e-5)

    @pytest.mark.parametrize("m", [200, 1000])
    def test_descriptor_form_breaks_ties_at_the_first_reference_row(self, m):
        """Duplicated reference rows (equal scores in different column groups) resolve to the smaller index, as
        ``argmin`` does."""
        g = torch.Generator().manual_seed(4)
        b = torch.nn.functional.normalize(torch.randn(m, 16, generator=g), dim=1)
        b[m - 1] = b[3]  # a later copy, in another group of columns
        b[130] = b[700 % m]
        a = b[[3, 700 % m, 130, m - 1]] + 1e-4
        i, _ = nearest_neighbors(a, b, exact=False)
        assert i.tolist() == [3, min(130, 700 % m), min(130, 700 % m), 3]

    def test_descriptor_form_empty_query(self):
        i, d = nearest_neighbors(torch.zeros(0, 4), torch.randn(3, 4), exact=False)
        assert i.shape == (0,) and d.shape == (0,)


class TestBidirectionalNearestNeighbors:
    # 255 / 257 columns: either side of the grouped row argmax; 40000: blocks of 32 rows, several per side
    @pytest.mark.parametrize("n,m", [(150, 5), (5, 150), (700, 255), (300, 257), (3000, 2900), (40, 40000)])
    def test_equals_two_one_way_searches(self, n, m):
        """One pass gives both directions of ``nearest_neighbors(exact=False)``, with exact distances."""
        g = torch.Generator().manual_seed(11)
        a = torch.nn.functional.normalize(torch.randn(n, 32, generator=g), dim=1)
        b = torch.nn.functional.normalize(torch.randn(m, 32, generator=g), dim=1)
        i, di, j, dj = bidirectional_nearest_neighbors(a, b)
        ref = torch.cdist(a.double(), b.double())
        assert i.shape == di.shape == (n,) and j.shape == dj.shape == (m,) and i.dtype == j.dtype == torch.int64
        assert torch.equal(i, nearest_neighbors(a, b, exact=False)[0]) and torch.equal(i, ref.argmin(dim=1))
        assert torch.equal(j, nearest_neighbors(b, a, exact=False)[0]) and torch.equal(j, ref.argmin(dim=0))
        assert torch.allclose(di.double(), ref.min(dim=1).values, atol=1e-5)
        assert torch.allclose(dj.double(), ref.min(dim=0).values, atol=1e-5)

    def test_ties_keep_the_first_row_in_both_directions(self):
        """Duplicated rows, in different blocks of ``a`` and different column groups of ``b``, resolve to the
        smaller index, as ``argmin`` does (40000 columns make blocks of 32 rows of ``a``)."""
        g = torch.Generator().manual_seed(12)
        a = torch.nn.functional.normalize(torch.randn(100, 16, generator=g), dim=1)
        b = torch.nn.functional.normalize(torch.randn(40000, 16, generator=g), dim=1)
        a[90] = a[2]  # blocks 0 and 2
        b[39999] = b[7]
        b[:5] = a[2] + 1e-3  # the five nearest to a[2] and a[90], all tied
        i, _, j, _ = bidirectional_nearest_neighbors(a, b)
        assert i[2] == i[90] == 0
        assert j[0] == 2 and j[39999] == j[7]

    def test_chunk_does_not_change_results(self):
        a, b, _ = feats()
        full = bidirectional_nearest_neighbors(a, b)
        for x, y in zip(bidirectional_nearest_neighbors(a, b, chunk=32), full):
            assert torch.equal(x, y)

    def test_empty_side(self):
        i, di, j, dj = bidirectional_nearest_neighbors(torch.zeros(0, 4), torch.randn(3, 4))
        assert i.shape == di.shape == (0,) and j.shape == (3,) and bool(torch.isinf(dj).all())


class TestMatchFeatures:
    def test_mutual_recovers_permutation(self):
        a, b, perm = feats()
        corr = match_features(a, b, mode="mutual")
        inverse = torch.argsort(perm)
        assert corr.shape == (50, 2) and torch.equal(corr[:, 1], inverse[corr[:, 0]])

    def test_modes(self):
        a, b, _ = feats()
        b2 = torch.cat([b, b[:5] + 1e-3])  # duplicates break mutuality for 5 points
        nn = match_features(a, b2, mode="nn")
        mutual = match_features(a, b2, mode="mutual")
        both = match_features(a, b2, mode="bidirectional")
        assert nn.shape[0] == 50 and mutual.shape[0] <= 50 and both.shape[0] >= nn.shape[0]
        assert len({tuple(r) for r in both.tolist()}) == both.shape[0]  # no duplicates

    def test_ratio_and_cap(self):
        a, b, _ = feats()
        assert match_features(a, b, ratio=0.5).shape[0] <= 50
        capped = match_features(a, b, max_correspondences=10)
        assert capped.shape == (10, 2)

    def test_empty_and_errors(self):
        assert match_features(torch.zeros(0, 4), torch.zeros(3, 4)).shape == (0, 2)
        with pytest.raises(ValueError, match="tgt_feats"):
            match_features(torch.zeros(3, 4), torch.zeros(3, 5))
        with pytest.raises(ValueError, match="mode"):
            match_features(torch.zeros(3, 4), torch.zeros(3, 4), mode="best")
        with pytest.raises(ValueError, match="ratio"):
            match_features(torch.zeros(3, 4), torch.zeros(3, 4), ratio=2.0)


def _mutual_reference(a, b):
    """Brute force: full distance matrix, argmin both ways (first index on ties)."""
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    s2t = d.argmin(dim=1)
    t2s = d.argmin(dim=0)
    i = torch.arange(a.shape[0])
    keep = t2s[s2t] == i
    return i[keep], s2t[keep]


@pytest.mark.parametrize("chunk", [7, 64, 4096])
@pytest.mark.parametrize("m", [250, 257, 700])  # 257, 700: the two-stage row argmax over padded column groups
def test_mutual_nearest_neighbors_equals_brute_force(chunk, m):
    from pcr_tta.matching import mutual_nearest_neighbors

    g = torch.Generator().manual_seed(5)
    a = torch.nn.functional.normalize(torch.randn(300, 16, generator=g, dtype=torch.float64), dim=1)
    b = torch.nn.functional.normalize(torch.randn(m, 16, generator=g, dtype=torch.float64), dim=1)
    i, j, dist = mutual_nearest_neighbors(a, b, chunk=chunk)
    ri, rj = _mutual_reference(a, b)
    assert torch.equal(i, ri) and torch.equal(j, rj) and i.numel() > 20
    assert torch.allclose(dist, (a[i] - b[j]).norm(dim=1), atol=1e-6)


def test_mutual_nearest_neighbors_is_one_to_one_under_ties():
    """Identical descriptors (flat regions give them) must not give several sources the same target."""
    from pcr_tta.matching import mutual_nearest_neighbors

    a = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    b = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    i, j, _ = mutual_nearest_neighbors(a, b)
    assert i.tolist() == [0, 2] and j.tolist() == [0, 1]
    assert j.unique().numel() == j.numel()
