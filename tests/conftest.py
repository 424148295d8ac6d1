"""Shared fixtures: where the real datasets live, and the rule for skipping without them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def datasets_dir() -> Path:
    """``$QSHAPE_DATASETS``, else ``../shared/datasets`` beside the checkout."""
    return Path(os.environ.get("QSHAPE_DATASETS", REPO.parent / "shared" / "datasets"))


def require(condition: bool, reason: str) -> None:
    """Skip with ``reason`` when ``condition`` fails, except under CI=true where it must hold."""
    if condition:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"required under CI=true: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def horse():
    """The horse-gallop sequence (48 frames, 8431 vertices) from shared/datasets."""
    path = datasets_dir() / "horse-gallop.npz"
    require(path.exists(), f"dataset {path} is absent (set QSHAPE_DATASETS)")
    with np.load(path) as d:
        return d["vertices"], d["faces"].astype(np.int64)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
