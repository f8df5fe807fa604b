"""Shared fixtures: small seeded pairs and a tiny reference model, so every test runs in well under a second."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hypothesis import settings

from helpers import surface_pair, tiny_model
from pcr_tta.models.reference import ReferenceModel
from pcr_tta.types import RegistrationPair

torch.set_num_threads(1)

# The fuzz tests draw the same examples on every run, so a failure in CI reproduces on any machine (a random search
# found a new one in CI, not locally). `pytest --hypothesis-profile=explore` searches fresh examples.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("ci")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def pair() -> RegistrationPair:
    return surface_pair(0)


@pytest.fixture
def model() -> ReferenceModel:
    return tiny_model()


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA
