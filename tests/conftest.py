"""Shared fixtures: the real View-of-Delft example frames from ../shared (never copied here)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VOD_EXAMPLE = Path(os.environ.get("T2S_VOD_EXAMPLE", REPO.parent / "shared" / "vod_example"))


@pytest.fixture(scope="session")
def vod_example() -> Path:
    """Root of the two real VoD frames; skipped with a reason when the folder is absent."""
    if not (VOD_EXAMPLE / "lidar" / "training").is_dir():
        pytest.skip(f"real VoD example frames not found at {VOD_EXAMPLE} "
                    f"(set T2S_VOD_EXAMPLE to their folder)")
    return VOD_EXAMPLE


@pytest.fixture(autouse=True)
def _private_sample_cache(tmp_path_factory, monkeypatch):
    """Presets with a sample cache (lite) write into a per-session folder, not the user's
    ~/.cache/t2s (t2s.data.dataset.user_cache_root)."""
    monkeypatch.setenv("T2S_CACHE", str(tmp_path_factory.getbasetemp() / "t2s-cache"))
