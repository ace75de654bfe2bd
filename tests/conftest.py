"""Shared fixtures: small synthetic datasets made by the project itself (no downloads)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """The `tiny` synthetic scene (seed 0), generated once per test session."""
    from casa_plugin.synth import generate_dataset

    root = tmp_path_factory.mktemp("tiny") / "scene"
    generate_dataset(root, preset="tiny", seed=0)
    return root
