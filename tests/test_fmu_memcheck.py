"""The FMU binaries have no memory errors and no leaks: a C driver (tests/fmu_memcheck_driver.c)
walks each FMU through its whole life cycle and the awkward corners of the API (NULL arrays with
zero and non-zero lengths, bad values, rejected and diverging steps with rollback, state get/set/serialise into fresh and
reused buffers, reset and re-run, terminate and read afterwards) under valgrind's memcheck, an
independent judge of every read, write and allocation. The driver also checks the FMI statuses
and that a restored state and a reset reproduce the first run bit-exactly."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from fmpy import extract, read_model_description

from fmu_harness import pendulum_fmus  # noqa: F401  (fixture)

DRIVER = Path(__file__).with_name("fmu_memcheck_driver.c")

pytestmark = pytest.mark.skipif(shutil.which("valgrind") is None or shutil.which("gcc") is None,
                                reason="valgrind and gcc are needed")


@pytest.fixture(scope="module")
def driver(tmp_path_factory) -> Path:
    from m03_plant.fmu_build import fmi_header_dir
    exe = tmp_path_factory.mktemp("memcheck") / "fmu_memcheck_driver"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-g", "-I",
                    str(fmi_header_dir()), str(DRIVER), "-o", str(exe), "-ldl", "-lm"],
                   check=True, capture_output=True, text=True)
    return exe


def memcheck(driver: Path, fmu: Path, tmp_path: Path, steps: int) -> str:
    """Runs the driver under valgrind; returns its summary line."""
    md = read_model_description(str(fmu))
    version = md.fmiVersion[0]
    token = md.guid if version == "2" else md.instantiationToken
    d = Path(extract(str(fmu), unzipdir=tmp_path / fmu.stem))
    platform = "linux64" if version == "2" else "x86_64-linux"
    lib = d / "binaries" / platform / f"{md.coSimulation.modelIdentifier}.so"
    n_vars = max(v.valueReference for v in md.modelVariables) + 1
    substep_vr = next(v.valueReference for v in md.modelVariables if v.name == "solver.substep")
    booleans = [str(v.valueReference) for v in md.modelVariables if v.type == "Boolean"]
    r = subprocess.run(["valgrind", "-q", "--error-exitcode=99", "--leak-check=full",
                        "--errors-for-leak-kinds=definite,indirect,possible",
                        str(driver), version, str(lib), token, str(n_vars), str(steps),
                        str(substep_vr), *([",".join(booleans)] if booleans else [])],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"exit {r.returncode}:\n{r.stdout}\n{r.stderr[-4000:]}"
    assert "checks failed: 0" in r.stdout
    return r.stdout


@pytest.mark.parametrize("version", [2, 3])
def test_test_plant_fmu_memcheck(driver, pendulum_fmus, version, tmp_path):
    memcheck(driver, pendulum_fmus[version], tmp_path, steps=50)


@pytest.mark.parametrize("key", ["m03_fmi2", "m03_fmi3"])
def test_m03_fmu_memcheck(driver, fmu_files, key, tmp_path):
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    out = memcheck(driver, fmu_files[key], tmp_path, steps=20)
    assert "diverged: yes" in out     # the rollback path ran under memcheck too
