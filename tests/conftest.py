"""Shared test fixtures: where the project's shared data and the built FMUs are."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    """The steering repository's shared/ folder: $M03_SHARED, else ../shared beside the clone."""
    return Path(os.environ.get("M03_SHARED", ROOT.parent / "shared"))


def fmu_dir() -> Path:
    """Where `make fmu` puts the FMUs: $M03_FMU_DIR, else build/fmu."""
    return Path(os.environ.get("M03_FMU_DIR", ROOT / "build" / "fmu"))


@pytest.fixture(scope="session")
def real_data_dir() -> Path:
    d = shared_dir() / "data" / "real"
    if not d.is_dir():
        pytest.fail(f"real data folder not found at {d} (set M03_SHARED)")
    return d


@pytest.fixture(scope="session")
def fmu_files() -> dict[str, Path]:
    """The project's FMUs as {"<model>_fmi<v>": path}, built once per session into fmu_dir() by
    `m03 build-fmu` when missing or stale (models the registry does not have yet are absent)."""
    from m03_plant.fmu_build import build_all
    build_all(fmu_dir(), required=False, log=lambda *_: None)
    return {p.stem: p for p in sorted(fmu_dir().glob("*_fmi[23].fmu"))}
