"""Shared fixtures: the real-data folder (DEEPVIO_REALDATA) and seeded synthetic data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Root of the real test data; skips the test with a reason when unset."""
    value = os.environ.get("DEEPVIO_REALDATA")
    if not value:
        pytest.skip("DEEPVIO_REALDATA is not set: real-data tests need the shared realdata folder")
    root = Path(value)
    if not root.is_dir():
        pytest.skip(f"DEEPVIO_REALDATA={value} is not a folder")
    return root
