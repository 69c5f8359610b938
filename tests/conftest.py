"""Shared fixtures: the blueprint model and the Table 1 truth."""

from __future__ import annotations

import pytest

from calib.model import ShoulderModel, default_model
from calib.simulate import TABLE1_TRUTH


@pytest.fixture(scope="session")
def model() -> ShoulderModel:
    return default_model()


@pytest.fixture(scope="session")
def table1_model(model: ShoulderModel) -> ShoulderModel:
    return model.with_values(TABLE1_TRUTH)
