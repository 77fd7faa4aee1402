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


def need_shared(path: Path, what: str) -> Path:
    """``path`` inside the shared folder, or, when it is missing, a message naming it: a failure
    where the shared folder is required (``M03_REQUIRE_SHARED=1``, set by .ci/run), else a skip
    (a clone of its own, without the steering repository's shared/ beside it)."""
    if not path.exists():
        msg = (f"{what} not found at {path} (set M03_SHARED to the shared folder, or put it "
               f"beside the clone as ../shared)")
        if os.environ.get("M03_REQUIRE_SHARED"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def real_data_dir() -> Path:
    return need_shared(shared_dir() / "data" / "real", "real data folder")


@pytest.fixture(scope="session")
def fmu_files() -> dict[str, Path]:
    """The project's FMUs as {"<model>_fmi<v>": path}, built once per session into fmu_dir() by
    `m03 build-fmu` when missing or stale (models the registry does not have yet are absent)."""
    from m03_plant.fmu_build import build_all
    build_all(fmu_dir(), required=False, log=lambda *_: None)
    return {p.stem: p for p in sorted(fmu_dir().glob("*_fmi[23].fmu"))}


@pytest.fixture
def fmu_input_writes(monkeypatch) -> list[float]:
    """The FMU time of every input latch of the co-simulation master's stepper (its command
    vector written into the FMU: ``FmuStepper.latch``, compiled or interpreted) while the test
    runs."""
    from can_emulator import cosim
    writes = []

    class Counted(cosim.FmuStepper):
        def latch(self):
            writes.append(self.port.time)
            super().latch()
    monkeypatch.setattr(cosim, "FmuStepper", Counted)
    return writes
