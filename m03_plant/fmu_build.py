"""FMU packaging: modelDescription.xml (FMI 2.0 and 3.0), compilation, the .fmu archive.

``build_fmu(model, fmi_version, out_dir)`` turns a PlantModel into ``<out_dir>/<name>_fmi<v>.fmu``:
generated model core (``m03_plant.codegen``) + the shared glue in ``fmu_src/`` + the FMI headers
of the installed fmpy, compiled with gcc into ``binaries/linux64`` (FMI 2) or
``binaries/x86_64-linux`` (FMI 3), and the complete sources under ``sources/`` (with
``buildDescription.xml`` for FMI 3 and a ``<SourceFiles>`` element for FMI 2) so that other
platforms can rebuild the binary.

``m03 build-fmu --out DIR [--model NAME ...]`` builds both FMI versions of ``m03`` and
``joint_bench`` (those the model registry has), skipping an FMU whose inputs (model package
sources and parameter files, glue sources, tool versions, build options) are unchanged.
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import casadi as ca

from . import codegen
from .framework import PlantModel

PACKAGE_DIR = Path(__file__).resolve().parent
GLUE_DIR = PACKAGE_DIR.parent / "fmu_src"
GLUE_SOURCES = ("instance.c", "cosimulation.c")
GLUE_HEADERS = ("model.h",)
DEFAULT_MODELS = ("m03", "joint_bench")
FMI_VERSIONS = (2, 3)
PLATFORM_DIR = {2: "linux64", 3: "x86_64-linux"}

CC = os.environ.get("CC", "gcc")
#: Glue: every warning is an error. The CasADi-generated core is held to the same flags except
#: unused parameters (CasADi's function template always takes iw, w and mem).
CFLAGS = ["-std=c99", "-O2", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wextra", "-Wpedantic",
          "-Werror"]
CORE_EXTRA_CFLAGS = ["-Wno-unused-parameter"]

LOG_CATEGORIES = (
    ("logEvents", "life cycle, parameter changes"),
    ("logStatusWarning", "warnings"),
    ("logStatusError", "errors: rejected calls and values, diverged steps (always logged)"),
)


class BuildError(RuntimeError):
    """An FMU could not be built; the message names the model, the step and the cause."""


# ---- units ---------------------------------------------------------------------------------

# SI base-unit exponents (kg, m, s, A, K, mol, cd, rad) and factor of each unit atom.
_BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
_ATOMS: dict[str, tuple[float, dict[str, int]]] = {
    "1": (1.0, {}), "kg": (1.0, {"kg": 1}), "g": (1e-3, {"kg": 1}), "m": (1.0, {"m": 1}),
    "mm": (1e-3, {"m": 1}), "s": (1.0, {"s": 1}), "ms": (1e-3, {"s": 1}), "A": (1.0, {"A": 1}),
    "K": (1.0, {"K": 1}), "mol": (1.0, {"mol": 1}), "cd": (1.0, {"cd": 1}),
    "rad": (1.0, {"rad": 1}), "deg": (math.pi / 180, {"rad": 1}),
    "rpm": (2 * math.pi / 60, {"rad": 1, "s": -1}), "Hz": (1.0, {"s": -1}),
    "N": (1.0, {"kg": 1, "m": 1, "s": -2}), "J": (1.0, {"kg": 1, "m": 2, "s": -2}),
    "W": (1.0, {"kg": 1, "m": 2, "s": -3}), "Pa": (1.0, {"kg": 1, "m": -1, "s": -2}),
    "V": (1.0, {"kg": 1, "m": 2, "s": -3, "A": -1}),
}
_FACTOR_RE = re.compile(r"^([A-Za-z]+|1)(-?\d+)?$")


def unit_to_base(unit: str) -> tuple[float, dict[str, int]]:
    """Parses a Modelica-style unit string (``N.m.s/rad``, ``m/s2``, ``kg.m2``; ``*`` also
    multiplies) into a factor and
    SI base-unit exponents; ValueError naming the unit and the unknown part."""
    parts = unit.split("/")
    factor, exps = 1.0, {b: 0 for b in _BASE}
    for k, part in enumerate(parts):
        sign = 1 if k == 0 else -1
        for token in re.split(r"[.*]", part):
            m = _FACTOR_RE.match(token)
            if not m or m.group(1) not in _ATOMS:
                raise ValueError(f"unit {unit!r}: unknown unit {token!r} (known: "
                                 f"{', '.join(sorted(_ATOMS))}, with '.', '/' and exponents)")
            atom_factor, atom = _ATOMS[m.group(1)]
            power = sign * int(m.group(2) or 1)
            factor *= atom_factor ** power
            for b, e in atom.items():
                exps[b] += e * power
    return factor, {b: e for b, e in exps.items() if e}


def _unit_definitions(variables) -> str:
    units = sorted({v.unit for v in variables if v.unit})
    lines = ["  <UnitDefinitions>"]
    for u in units:
        try:
            factor, exps = unit_to_base(u)
        except ValueError as e:
            users = [v.name for v in variables if v.unit == u]
            raise BuildError(f"{e} (used by {', '.join(users)})") from None
        attrs = "".join(f' {b}="{e}"' for b, e in exps.items())
        if factor != 1.0:
            attrs += f' factor="{factor!r}"'
        lines.append(f"    <Unit name={quoteattr(u)}><BaseUnit{attrs}/></Unit>")
    lines.append("  </UnitDefinitions>")
    return "\n".join(lines)


# ---- modelDescription.xml --------------------------------------------------------------------

def _num(x: float) -> str:
    return repr(float(x))


def _variable_attrs(v: codegen.FmuVariable) -> str:
    a = f"name={quoteattr(v.name)} valueReference=\"{v.vr}\""
    if v.description:
        a += f" description={quoteattr(v.description)}"
    a += f" causality=\"{v.causality}\" variability=\"{v.variability}\""
    if v.initial:
        a += f" initial=\"{v.initial}\""
    return a


def _value_attrs(v: codegen.FmuVariable) -> str:
    if v.type == "Boolean":
        return "" if v.start is None else f' start="{"true" if v.start > 0.5 else "false"}"'
    a = ""
    if v.unit:
        a += f" unit={quoteattr(v.unit)}"
    if v.min is not None and math.isfinite(v.min):
        a += f" min=\"{_num(v.min)}\""
    if v.max is not None and math.isfinite(v.max):
        a += f" max=\"{_num(v.max)}\""
    if v.start is not None:
        a += f" start=\"{_num(v.start)}\""
    return a


def _source_files(gen: codegen.GeneratedModel, fmi_version: int) -> list[str]:
    return [f"fmi{fmi_version}Functions.c", *GLUE_SOURCES,
            *(f for f in gen.files if f.endswith(".c"))]


def _tool() -> str:
    return f"m03_plant.fmu_build (CasADi {ca.__version__})"


#: Who the FMUs come from (modelDescription ``author``, ``copyright``); the version and licence
#: are the installed package's (pyproject.toml).
AUTHOR = "M03 co-simulation team"
_DISTRIBUTION = "m03-cosim"


def _package_version_license() -> tuple[str, str]:
    """(version, licence) of the m03-cosim distribution; ("0+unknown", "see the sources") when
    the package is not installed (a bare source tree)."""
    from importlib import metadata
    try:
        md = metadata.metadata(_DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "0+unknown", "see the sources"
    lic = md.get("License-Expression") or md.get("License") or "see the sources"
    return md["Version"], lic


def generation_date() -> str:
    """The modelDescription's ``generationDateAndTime`` (ISO 8601, UTC): deterministic, so equal
    inputs give byte-identical FMUs. ``SOURCE_DATE_EPOCH`` (the reproducible-builds convention)
    when set; else the committer date of the clone's HEAD commit (the sources an FMU is
    generated from); else the newest modification time of the model package's and glue's
    files (a source tree without git)."""
    import datetime as dt
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is None:
        try:
            r = subprocess.run(["git", "-C", str(PACKAGE_DIR), "log", "-1", "--format=%ct"],
                               capture_output=True, text=True, timeout=10)
            if r.returncode == 0 and r.stdout.strip().isdigit():
                epoch = r.stdout.strip()
        except (OSError, subprocess.SubprocessError):
            pass
    if epoch is None:
        files = [*PACKAGE_DIR.rglob("*.py"), *PACKAGE_DIR.rglob("*.toml"), *GLUE_DIR.glob("*.[ch]")]
        epoch = str(int(max(f.stat().st_mtime for f in files)))
    try:
        t = dt.datetime.fromtimestamp(int(epoch), dt.timezone.utc)
    except (ValueError, OverflowError, OSError) as e:
        raise BuildError(f"SOURCE_DATE_EPOCH={epoch!r} is not a Unix time in seconds ({e})") from None
    return t.strftime("%Y-%m-%dT%H:%M:%SZ")


def _header_attrs() -> str:
    """version, author, license, copyright and generationDateAndTime of fmiModelDescription (the
    same attributes in FMI 2.0 and 3.0)."""
    version, lic = _package_version_license()
    return (f"\n  version={quoteattr(version)}\n  author={quoteattr(AUTHOR)}"
            f"\n  copyright={quoteattr(AUTHOR)}\n  license={quoteattr(lic)}"
            f"\n  generationDateAndTime=\"{generation_date()}\"")


def model_description_fmi2(model: PlantModel, gen: codegen.GeneratedModel) -> str:
    """FMI 2.0 Co-Simulation modelDescription.xml text.

    ``time`` is left out: FMI 2 makes the independent variable optional (implicitly ``time`` in
    s) and FMI Library (used by OSP libcosim) rejects its declaration without a start value,
    which the standard forbids for it. Value references are the same as in the FMI 3 build."""
    listed = [v for v in gen.variables if v.causality != "independent"]
    # FMI 2 ModelStructure refers to variables by 1-based position in ModelVariables.
    position = {v.name: i + 1 for i, v in enumerate(listed)}
    sources = "\n".join(f'      <File name="{f}"/>' for f in _source_files(gen, 2))
    mv = []
    for v in listed:
        mv.append(f"    <!-- {position[v.name]} -->\n    <ScalarVariable {_variable_attrs(v)}>"
                  f"<{'Real' if v.type == 'Float64' else v.type}{_value_attrs(v)}/></ScalarVariable>")
    outputs, initial = [], []
    for v in listed:
        if v.causality == "calculatedParameter":   # initial unknowns too (FMI 2.0, 2.2.8)
            initial.append(f'      <Unknown index="{position[v.name]}"/>')
        if v.causality != "output":
            continue
        deps = " ".join(str(position[d]) for d in gen.output_dependencies[v.name])
        outputs.append(f'      <Unknown index="{position[v.name]}" dependencies="{deps}"/>')
        initial.append(f'      <Unknown index="{position[v.name]}"/>')
    cats = "\n".join(f"    <Category name=\"{n}\" description={quoteattr(d)}/>"
                     for n, d in LOG_CATEGORIES)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName={quoteattr(model.name)}
  guid="{gen.token}"
  description={quoteattr(_description(model, gen))}
  generationTool={quoteattr(_tool())}{_header_attrs()}
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <CoSimulation
    modelIdentifier="{gen.identifier}"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="true"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">
    <SourceFiles>
{sources}
    </SourceFiles>
  </CoSimulation>
{_unit_definitions(gen.variables)}
  <LogCategories>
{cats}
  </LogCategories>
  <DefaultExperiment startTime="0" stopTime="2" stepSize="0.001"/>
  <ModelVariables>
{chr(10).join(mv)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{chr(10).join(outputs)}
    </Outputs>
    <InitialUnknowns>
{chr(10).join(initial)}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def model_description_fmi3(model: PlantModel, gen: codegen.GeneratedModel) -> str:
    """FMI 3.0 Co-Simulation modelDescription.xml text."""
    v_by_name = {v.name: v for v in gen.variables}
    mv = [f"    <{v.type} {_variable_attrs(v)}{_value_attrs(v)}/>" for v in gen.variables]
    outputs, initial = [], []
    for v in gen.variables:
        if v.causality == "calculatedParameter":   # initial unknowns too (FMI 3.0, 2.4.8)
            initial.append(f'    <InitialUnknown valueReference="{v.vr}"/>')
        if v.causality != "output":
            continue
        deps = " ".join(str(v_by_name[d].vr) for d in gen.output_dependencies[v.name])
        outputs.append(f'    <Output valueReference="{v.vr}" dependencies="{deps}"/>')
        initial.append(f'    <InitialUnknown valueReference="{v.vr}"/>')
    cats = "\n".join(f"    <Category name=\"{n}\" description={quoteattr(d)}/>"
                     for n, d in LOG_CATEGORIES)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="3.0"
  modelName={quoteattr(model.name)}
  instantiationToken="{gen.token}"
  description={quoteattr(_description(model, gen))}
  generationTool={quoteattr(_tool())}{_header_attrs()}
  variableNamingConvention="structured">
  <CoSimulation
    modelIdentifier="{gen.identifier}"
    canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUState="true"
    canSerializeFMUState="true"
    canBeInstantiatedOnlyOncePerProcess="false"
    providesDirectionalDerivatives="false"
    providesAdjointDerivatives="false"
    maxOutputDerivativeOrder="0"
    hasEventMode="false"
    providesIntermediateUpdate="false"
    canReturnEarlyAfterIntermediateUpdate="false"
    fixedInternalStepSize="{_num(gen.substep)}"/>
{_unit_definitions(gen.variables)}
  <LogCategories>
{cats}
  </LogCategories>
  <DefaultExperiment startTime="0" stopTime="2" stepSize="0.001"/>
  <ModelVariables>
{chr(10).join(mv)}
  </ModelVariables>
  <ModelStructure>
{chr(10).join(outputs)}
{chr(10).join(initial)}
  </ModelStructure>
</fmiModelDescription>
"""


def build_description_fmi3(gen: codegen.GeneratedModel) -> str:
    files = "\n".join(f'      <SourceFile name="{f}"/>' for f in _source_files(gen, 3))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="{gen.identifier}" description="gcc/clang/MSVC, C99; link libm where separate">
    <SourceFileSet language="C99">
{files}
    </SourceFileSet>
    <Library name="m" description="the C math library (sin, cos, sqrt, ...): link it where it is separate from the C library (-lm on Linux)"/>
  </BuildConfiguration>
</fmiBuildDescription>
"""


def documentation_html(model: PlantModel, gen: codegen.GeneratedModel, fmi_version: int) -> str:
    """``documentation/index.html``: the model's notes and every variable with value reference,
    causality, unit, range, start and provenance (what FMI tools show as the FMU's manual)."""
    from html import escape
    rows = []
    for v in gen.variables:
        rng = "" if v.min is None and v.max is None else \
            f"[{'' if v.min is None else _num(v.min)}, {'' if v.max is None else _num(v.max)}]"
        start = "" if v.start is None else _num(v.start)
        rows.append("<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in (
            v.vr, v.name, v.causality, v.variability, v.unit, rng, start, v.description)) + "</tr>")
    notes = "".join(f"<li>{escape(n)}</li>" for n in model.notes)
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{escape(model.name)} (FMI {fmi_version}.0 CS)</title>
<style>body{{font-family:sans-serif;max-width:75em}} td,th{{border:1px solid #ccc;padding:2px 5px;
font-size:90%;vertical-align:top}} table{{border-collapse:collapse}}</style></head><body>
<h1>{escape(model.name)} &mdash; FMI {fmi_version}.0 Co-Simulation</h1>
<p>{escape(_description(model, gen))}</p>
<h2>Notes</h2><ul>{notes or "<li>none</li>"}</ul>
<h2>Solver</h2><p>Each doStep(h) takes ceil(h / solver.substep) equal sub-steps of the generated
{escape(gen.scheme)} step; inputs are held over the step. A step that makes the state non-finite
returns an error, names the state and rolls back to the start of the step.</p>
<h2>Variables</h2><table><tr><th>vr</th><th>name</th><th>causality</th><th>variability</th>
<th>unit</th><th>range</th><th>start</th><th>description and source</th></tr>
{chr(10).join(rows)}
</table><p>Generated by {escape(_tool())}; sources in <code>sources/</code>.</p></body></html>
"""


def _description(model: PlantModel, gen: codegen.GeneratedModel) -> str:
    notes = " ".join(model.notes)
    return (f"{model.description}. Fixed-step {gen.scheme} solver, sub-step "
            f"{gen.substep:g} s (parameter {codegen.SOLVER_SUBSTEP_NAME})."
            + (f" Notes: {notes}" if notes else ""))


# ---- compile and package -------------------------------------------------------------------

def fmi_header_dir() -> Path:
    """The FMI 2/3 headers shipped with the installed fmpy (never committed here)."""
    import fmpy
    d = Path(fmpy.__file__).parent / "c-code"
    if not (d / "fmi2Functions.h").is_file() or not (d / "fmi3Functions.h").is_file():
        raise BuildError(f"FMI headers not found in {d} (is fmpy installed completely?)")
    return d


def _fmi_headers(fmi_version: int) -> list[Path]:
    d = fmi_header_dir()
    return sorted(d.glob(f"fmi{fmi_version}*.h"))


def _run(cmd: list[str], what: str) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise BuildError(f"{what} failed ({' '.join(cmd[:3])} ...):\n{r.stderr.strip()}")


def compile_binary(sources_dir: Path, source_files: list[str], output: Path,
                   core_files: set[str], cache_dir: Path | None = None) -> None:
    """Compiles ``source_files`` (in ``sources_dir``) into the shared library ``output``.

    With ``cache_dir``, the objects of the (large, version-independent) generated core files are
    kept there under a hash of their source, headers, flags and compiler, so the FMI 2 and FMI 3
    builds of one model compile the core once."""
    with tempfile.TemporaryDirectory(prefix="m03_obj_") as obj_dir:
        objects = []
        for f in source_files:
            obj = Path(obj_dir) / (Path(f).stem + ".o")
            flags = CFLAGS + (CORE_EXTRA_CFLAGS if f in core_files else [])
            cached = None
            if cache_dir is not None and f.endswith("_core.c"):   # self-contained CasADi C
                h = hashlib.sha256(repr((flags, _compiler_version())).encode())
                h.update((sources_dir / f).read_bytes())
                h.update((sources_dir / (Path(f).stem + ".h")).read_bytes())
                cached = cache_dir / f"{Path(f).stem}-{h.hexdigest()[:24]}.o"
                if cached.is_file():
                    objects.append(str(cached))
                    continue
            _run([CC, *flags, "-I", str(sources_dir), "-c", str(sources_dir / f), "-o", str(obj)],
                 f"compiling {f}")
            if cached is not None:
                cache_dir.mkdir(parents=True, exist_ok=True)
                for old in cache_dir.glob(f"{Path(f).stem}-*.o"):   # keep one per core
                    old.unlink()
                tmp = cached.with_name(f".{cached.name}.{os.getpid()}.partial")
                shutil.copy(obj, tmp)
                tmp.replace(cached)
            objects.append(str(obj))
        output.parent.mkdir(parents=True, exist_ok=True)
        _run([CC, "-shared", "-o", str(output), *objects, "-lm"], f"linking {output.name}")


def _write_zip(root: Path, fmu_path: Path) -> None:
    """Zips ``root`` into ``fmu_path`` with sorted entries and fixed timestamps (reproducible)."""
    tmp = fmu_path.with_name(f".{fmu_path.name}.{os.getpid()}.partial")   # unique per builder
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(p for p in root.rglob("*") if p.is_file()):
            info = zipfile.ZipInfo(f.relative_to(root).as_posix(), date_time=(2024, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, f.read_bytes())
    tmp.replace(fmu_path)   # an interrupted build never leaves a half-written .fmu


def build_fmu(model: PlantModel, fmi_version: int, out_dir: Path | str, *,
              scheme: str = codegen.DEFAULT_SCHEME, substep: float = codegen.DEFAULT_SUBSTEP,
              step_function: ca.Function | None = None, fmu_name: str | None = None,
              object_cache: Path | None = None) -> Path:
    """Generates, compiles and zips one Co-Simulation FMU; returns the .fmu path
    (``<out_dir>/<model.name>_fmi<v>.fmu`` unless ``fmu_name`` is given). ``object_cache``: a
    folder where the compiled model core is reused between builds. BuildError naming the
    model and the failing step."""
    if fmi_version not in FMI_VERSIONS:
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    if not (GLUE_DIR / "model.h").is_file():
        raise BuildError(f"the FMI glue sources are not at {GLUE_DIR} (fmu_src/ beside m03_plant/); "
                         f"use the project from a clone (pip install -e .)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu_path = out_dir / (fmu_name or f"{model.name}_fmi{fmi_version}.fmu")
    with tempfile.TemporaryDirectory(prefix=f"m03_{model.name}_fmi{fmi_version}_") as tmp:
        root = Path(tmp)
        src = root / "sources"
        try:
            gen = codegen.generate_sources(model, src, scheme=scheme, substep=substep,
                                           step_function=step_function)
        except (ValueError, RuntimeError) as e:
            raise BuildError(f"{model.name}: code generation failed: {e}") from e
        for f in (f"fmi{fmi_version}Functions.c", *GLUE_SOURCES, *GLUE_HEADERS):
            shutil.copy(GLUE_DIR / f, src / f)
        for h in _fmi_headers(fmi_version):
            shutil.copy(h, src / h.name)
        files = _source_files(gen, fmi_version)
        binary = root / "binaries" / PLATFORM_DIR[fmi_version] / f"{gen.identifier}.so"
        compile_binary(src, files, binary, core_files={f for f in gen.files if f.endswith(".c")},
                       cache_dir=object_cache)
        if fmi_version == 2:
            md = model_description_fmi2(model, gen)
        else:
            md = model_description_fmi3(model, gen)
            (src / "buildDescription.xml").write_text(build_description_fmi3(gen))
        (root / "modelDescription.xml").write_text(md)
        (root / "documentation").mkdir()
        (root / "documentation" / "index.html").write_text(
            documentation_html(model, gen, fmi_version))
        _write_zip(root, fmu_path)
    return fmu_path


# ---- m03 build-fmu ---------------------------------------------------------------------------

def inputs_digest(name: str, fmi_version: int, scheme: str, substep: float,
                  params: Path | None = None) -> str:
    """Hash of everything an FMU is built from: the model package's Python and parameter files,
    a user's parameter file, the glue sources, fmpy's FMI headers, tool versions and the build
    options."""
    h = hashlib.sha256()
    files = sorted([*PACKAGE_DIR.rglob("*.py"), *PACKAGE_DIR.rglob("*.toml"),
                    *GLUE_DIR.glob("*.[ch]"), *_fmi_headers(fmi_version),
                    *([Path(params)] if params is not None else [])])
    for f in files:
        if "__pycache__" in f.parts:
            continue
        h.update(f.name.encode())
        h.update(f.read_bytes())
    h.update(repr((name, fmi_version, scheme, substep, ca.__version__, CFLAGS,
                   CORE_EXTRA_CFLAGS, _compiler_version())).encode())
    return h.hexdigest()


def _compiler_version() -> str:
    try:
        return subprocess.run([CC, "--version"], capture_output=True, text=True).stdout
    except OSError as e:
        raise BuildError(f"C compiler {CC!r} not found ({e}); install gcc or set CC") from e


def _load_model(name: str, params: Path | None = None) -> PlantModel:
    from . import models  # the plant engineer's registry
    return models.build(name, params=None if params is None else str(params))


def build_all(out_dir: Path | str, names=DEFAULT_MODELS, fmi_versions=FMI_VERSIONS, *,
              scheme: str = codegen.DEFAULT_SCHEME, substep: float = codegen.DEFAULT_SUBSTEP,
              force: bool = False, required: bool = True, params: Path | str | None = None,
              log=print) -> list[Path]:
    """Builds ``<name>_fmi<v>.fmu`` for every name and version, skipping up-to-date ones.
    With ``required=False`` a model the registry does not (yet) have is skipped with a note.
    ``params``: a plant parameter file (e.g. one written by ``m03 ident --write-params``, which
    may declare ``[[effects]]``) used instead of the packaged defaults; only with one model name,
    since a parameter file belongs to one plant."""
    if params is not None:
        params = Path(params)
        if len(names) != 1:
            raise BuildError(f"a parameter file belongs to one plant: give exactly one model "
                             f"with it (got {', '.join(names) or 'none'})")
        if not params.is_file():
            raise BuildError(f"parameter file {params} not found")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    built = []
    for name in names:
        model = None
        for v in fmi_versions:
            fmu = out_dir / f"{name}_fmi{v}.fmu"
            stamp = out_dir / f".{name}_fmi{v}.inputs"
            digest = inputs_digest(name, v, scheme, substep, params)
            if not force and fmu.is_file() and stamp.is_file() and stamp.read_text() == digest:
                log(f"{fmu}: up to date")
                built.append(fmu)
                continue
            if model is None:
                try:
                    model = _load_model(name, params)
                except (ImportError, KeyError) as e:
                    if required:
                        raise BuildError(f"model {name!r} is not available: {e}") from e
                    log(f"{name}: skipped, not in the model registry yet ({e})")
                    break
                except ValueError as e:   # ParameterError: names the file and the key
                    raise BuildError(f"{name}: {e}") from e
            stamp.unlink(missing_ok=True)
            path = build_fmu(model, v, out_dir, scheme=scheme, substep=substep,
                             object_cache=out_dir / ".object-cache")
            stamp.write_text(digest)
            log(f"{path}: built")
            built.append(path)
    return built


def main(argv: list[str]) -> int:
    """``m03 build-fmu``: generate C from the CasADi models and build the FMI 2.0/3.0 Co-Simulation FMUs."""
    ap = argparse.ArgumentParser(prog="m03 build-fmu",
                                 description="Generate C from the CasADi models and build FMI 2.0 "
                                             "and FMI 3.0 Co-Simulation FMUs.")
    ap.add_argument("--out", required=True, type=Path, help="output folder for the .fmu files")
    ap.add_argument("--model", action="append", dest="models", metavar="NAME",
                    help=f"model to build (repeatable; default: {', '.join(DEFAULT_MODELS)}, "
                         f"those the registry has)")
    ap.add_argument("--fmi", action="append", type=int, choices=FMI_VERSIONS, dest="versions",
                    help="FMI version (repeatable; default: 2 and 3)")
    ap.add_argument("--scheme", default=codegen.DEFAULT_SCHEME,
                    help=f"integration scheme (default {codegen.DEFAULT_SCHEME})")
    ap.add_argument("--substep", type=float, default=codegen.DEFAULT_SUBSTEP,
                    help=f"default solver.substep in s (default {codegen.DEFAULT_SUBSTEP})")
    ap.add_argument("--force", action="store_true", help="rebuild even when up to date")
    ap.add_argument("--params", type=Path, metavar="P.toml",
                    help="plant parameter file instead of the packaged defaults (with one --model); "
                         "e.g. the file `m03 ident --write-params` wrote, effects included")
    a = ap.parse_args(argv)
    try:
        built = build_all(a.out, a.models or DEFAULT_MODELS, a.versions or FMI_VERSIONS,
                          scheme=a.scheme, substep=a.substep, force=a.force,
                          required=a.models is not None, params=a.params)
    except BuildError as e:
        print(f"m03 build-fmu: {e}", file=sys.stderr)
        return 1
    if not built:
        print("m03 build-fmu: no model could be built (the model registry has none of "
              f"{', '.join(a.models or DEFAULT_MODELS)})", file=sys.stderr)
        return 1
    return 0
