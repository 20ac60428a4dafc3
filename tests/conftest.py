"""Shared fixtures: isolated data/runs roots so no test touches the user's cache."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _isolated_roots(tmp_path, monkeypatch):
    monkeypatch.setenv("SKIMO_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("SKIMO_RUNS_DIR", str(tmp_path / "runs"))
    monkeypatch.setenv("SKIMO_GDRIVE_BASE", "http://127.0.0.1:9")  # never the real network
    yield
