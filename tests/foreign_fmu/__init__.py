"""A torque-driven FMU this project did not generate: built in the tests with PyPI pythonfmu
(FMI 2.0) and pythonfmu3 (FMI 3.0) from one plain-Python model (``shaft_physics.py``), with its
own names, degrees, rpm and a current input. Its wirings sit beside it:
``shaft_pendulum_fmi2.toml`` (units given in the wiring: pythonfmu declares none) and
``shaft_pendulum_fmi3.toml`` (units taken from the FMU's <UnitDefinitions>).

Their ``[controller]`` is ``hold_angle.py`` (python-can and the MIT codec only), holding the
shaft at 1 rad. ``build_foreign_fmus(dest)`` builds both FMUs into ``dest`` and copies the
wirings and the controller beside them (``[fmu] path`` is relative to the wiring file, the
controller command names ``{wiring_dir}/hold_angle.py``); it returns {"fmi2": wiring, "fmi3": wiring}.
"""
from __future__ import annotations

import shutil
from pathlib import Path

HERE = Path(__file__).resolve().parent
PHYSICS = HERE / "shaft_physics.py"
SLAVES = {"fmi2": ("pythonfmu", HERE / "shaft_pendulum_fmi2.py", "ShaftPendulumFmi2.fmu"),
          "fmi3": ("pythonfmu3", HERE / "shaft_pendulum_fmi3.py", "ShaftPendulumFmi3.fmu")}


def build_foreign_fmu(version: str, dest: Path) -> Path:
    """Build one of the foreign FMUs ("fmi2" or "fmi3") into dest; returns the .fmu path."""
    package, script, name = SLAVES[version]
    builder = __import__(f"{package}.builder", fromlist=["FmuBuilder"]).FmuBuilder
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    fmu = Path(builder.build_FMU(script, dest=dest, project_files=[PHYSICS]))
    assert fmu.name == name, fmu
    return fmu


def build_foreign_fmus(dest: Path) -> dict[str, Path]:
    """Both FMUs built into dest with their wirings copied beside them: {version: wiring path}."""
    out = {}
    shutil.copy(HERE / "hold_angle.py", Path(dest) / "hold_angle.py")
    for version in SLAVES:
        build_foreign_fmu(version, dest)
        wiring = HERE / f"shaft_pendulum_{version}.toml"
        out[version] = Path(shutil.copy(wiring, Path(dest) / wiring.name))
    return out
