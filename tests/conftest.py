"""Shared fixtures: where ``../shared/data`` is, and a skip for tests that need it."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

needs_shared = pytest.mark.skipif(
    not SHARED_DATA.is_dir(),
    reason=f"needs the shared test data at {SHARED_DATA} (absent on this machine)",
)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The ``../shared/data`` folder; tests using it must also carry ``@needs_shared``."""
    return SHARED_DATA
