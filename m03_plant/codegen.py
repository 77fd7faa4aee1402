"""C code generation for a PlantModel: the per-model half of an FMU.

``generate_sources(model, out_dir)`` writes the files that, together with the shared hand-written
glue in ``fmu_src/`` (which never changes per model), make a complete FMU source tree:

- ``<id>_core.c`` / ``<id>_core.h`` — CasADi-generated C for six functions:
  ``<id>_step(x, u, p, h) -> x_next`` (one step of the chosen fixed-step scheme),
  ``<id>_outputs(x, u, p) -> y``, ``<id>_initial_state(p) -> x0``,
  ``<id>_initial_residual(p) -> r`` (how far x0 is from the static equilibrium it solves for)
  ``<id>_start_mass_matrix(p) -> M`` (the mass matrix at x0, checked for definiteness)
  and ``<id>_derived(p) -> d`` (the model's derived quantities, ``PlantModel.derived``, each
  checked against its minimum at exitInitializationMode);
- ``config.h`` — model identifier, instantiation token, sizes, CasADi work sizes and the names of
  the three core functions;
- ``model_variables.c`` — the variable table indexed by value reference (storage, variability,
  start, min, max) that the glue uses for access and validation.

The same ``fmu_variables(model)`` list drives the C table here and both modelDescription.xml
files in ``m03_plant.fmu_build``, so value references cannot disagree between them.

Integration scheme (why the default is what it is) — see ``DEFAULT_SCHEME`` below and the
accuracy study in ``tests/test_fmu_integrator_choice.py``.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import casadi as ca

from .framework import PlantModel

#: The scheme generated into the FMU's step function (see ``m03_plant.integrators`` for the
#: available ones) and its default internal step. Why: README.md, section "FMU solver", and
#: ``tests/test_fmu_integrator_choice.py``. In short: the plants are stiff through
#: velocity-proportional forces (contact damping and regularised ground friction: real
#: eigenvalues near -6.7e3/s for M03 standing, to -2.5e4/s in a fall, more when a user raises
#: those tunable parameters), so explicit schemes live on a stability margin those parameters
#: move. The semi-implicit Verlet step treats them by backward Euler (stable at any step), the
#: motors' and cables' damping by the trapezoidal rule and the springs in the symplectic
#: Verlet frame (second order there: at 0.5 ms its standing error is about 6x below the
#: semi-implicit Euler's), and it needs no inverse mass matrix, so it costs about half a
#: semi-implicit Euler step. Its position update keeps the stiffest spring (contact,
#: omega ~ 1.2e3 rad/s) stable up to h < 2/omega = 1.7 ms: 0.5 ms leaves a margin above 3.
DEFAULT_SCHEME = "semi_implicit_verlet"
DEFAULT_SUBSTEP = 5e-4  # s: two sub-steps per 1 ms communication step

#: The glue's own parameters (model.h ``SOLVER_*``), exposed after the model's parameters.
SOLVER_SUBSTEP_NAME = "solver.substep"

Storage = Literal["time", "input", "parameter", "solver", "output", "state"]

_C_STORAGE = {
    "time": "StoreTime", "input": "StoreInput", "parameter": "StoreParameter",
    "solver": "StoreSolver", "output": "StoreOutput", "state": "StoreState",
}


@dataclass(frozen=True)
class FmuVariable:
    """One FMU variable: its value reference, where the glue stores it, and its FMI attributes."""
    vr: int
    name: str
    storage: Storage
    index: int                 # position in x, u, p, y or the solver array
    causality: str             # FMI: independent, input, parameter, calculatedParameter, output, local
    variability: str           # FMI: continuous, fixed, tunable, constant
    initial: str | None        # FMI: exact, calculated or None (not allowed for the causality)
    start: float | None
    min: float | None
    max: float | None
    unit: str
    description: str
    type: str = "Float64"      # FMI type: Float64 (FMI 2 Real) or Boolean


@dataclass(frozen=True)
class GeneratedModel:
    """What ``generate_sources`` produced: the files (names relative to ``out_dir``) and facts
    the packager needs."""
    identifier: str
    token: str
    scheme: str
    substep: float
    variables: tuple[FmuVariable, ...]
    files: tuple[str, ...]
    output_dependencies: dict[str, tuple[str, ...]]  # output name -> names of inputs it reads


def state_variable_name(state_name: str) -> str:
    """The FMU name of a model state (states are read-only locals, prefixed to stay distinct
    from outputs of the same physical name)."""
    return f"state.{state_name}"


def fmu_variables(model: PlantModel, substep: float = DEFAULT_SUBSTEP) -> tuple[FmuVariable, ...]:
    """The FMU's variables in value-reference order: time, inputs, parameters, solver
    parameters, outputs, states. ValueError naming the problem on duplicate names or
    non-finite start values.

    - The MIT motors' inputs start at the hold command (``m03_plant.hold.hold_inputs``: p_des at
      the initial angle, hold gains, the load's feed-forward, enabled), so the default
      experiment — start values alone — stands.
    - A parameter of variability ``constant`` (read when the model is built, e.g. the MIT
      protocol ranges that are the inputs' min/max) is a local constant: FMI lets a parameter be
      only fixed or tunable, and one an importer could set would pretend to change something.
    - An output that depends on the parameters alone (e.g. ``mass.total``) is a calculated
      parameter, fixed or, if it depends on a tunable parameter, tunable.
    """
    from .hold import hold_inputs
    out: list[FmuVariable] = []
    hold = hold_inputs(model)
    p_only = _parameter_only_outputs(model)
    tunable = {p.name for p in model.parameters if p.variability == "tunable"}

    def add(**kw):
        out.append(FmuVariable(vr=len(out), **kw))

    add(name="time", storage="time", index=0, causality="independent", variability="continuous",
        initial=None, start=None, min=None, max=None, unit="s", description="simulation time")
    booleans = boolean_inputs(model)
    for i, v in enumerate(model.inputs):
        start = hold.get(v.name, v.start)
        text = v.description + (" (start value: the hold command, m03_plant.hold)"
                                if v.name in hold else "")
        if v.name in booleans:
            add(name=v.name, storage="input", index=i, causality="input", variability="discrete",
                initial=None, start=1.0 if start > 0.5 else 0.0, min=0.0, max=1.0, unit="",
                description=text, type="Boolean")
            continue
        add(name=v.name, storage="input", index=i, causality="input", variability="continuous",
            initial=None, start=start, min=v.min, max=v.max, unit=v.unit, description=text)
    for i, p in enumerate(model.parameters):
        constant = p.variability == "constant"
        add(name=p.name, storage="parameter", index=i,
            causality="local" if constant else "parameter", variability=p.variability,
            initial="exact", start=p.value, min=p.min, max=p.max, unit=p.unit,
            description=_with_source(p.description, p.source)
            + (" (a constant of this FMU: the value it was built with)" if constant else ""))
    add(name=SOLVER_SUBSTEP_NAME, storage="solver", index=0, causality="parameter",
        variability="tunable", initial="exact", start=substep, min=1e-9, max=1.0, unit="s",
        description="largest internal fixed step of the solver; each doStep takes "
                    "ceil(h / solver.substep) equal sub-steps")
    for i, v in enumerate(model.outputs):
        if v.name in p_only:
            add(name=v.name, storage="output", index=i, causality="calculatedParameter",
                variability="tunable" if p_only[v.name] & tunable else "fixed",
                initial="calculated", start=None, min=None, max=None, unit=v.unit,
                description=v.description)
            continue
        add(name=v.name, storage="output", index=i, causality="output", variability="continuous",
            initial="calculated", start=None, min=None, max=None, unit=v.unit,
            description=v.description)
    for i, v in enumerate(model.states):
        add(name=state_variable_name(v.name), storage="state", index=i, causality="local",
            variability="continuous", initial="calculated", start=None, min=None, max=None,
            unit=v.unit, description=v.description or f"state {v.name}")

    seen: dict[str, int] = {}
    for v in out:
        if v.name in seen:
            raise ValueError(f"model {model.name!r}: FMU variable name {v.name!r} is used twice "
                             f"(value references {seen[v.name]} and {v.vr})")
        seen[v.name] = v.vr
        for attr in ("start", "min", "max"):
            val = getattr(v, attr)
            if val is not None and not math.isfinite(val) and attr == "start":
                raise ValueError(f"model {model.name!r}: {v.name}.{attr} = {val} is not finite")
        if v.min is not None and v.max is not None and v.min > v.max:
            raise ValueError(f"model {model.name!r}: {v.name} has min {v.min} > max {v.max}")
        if v.start is not None and ((v.min is not None and v.start < v.min)
                                    or (v.max is not None and v.start > v.max)):
            raise ValueError(f"model {model.name!r}: start {v.start} of {v.name} is outside "
                             f"[{v.min}, {v.max}]")
    return tuple(out)


def boolean_inputs(model: PlantModel) -> set[str]:
    """Inputs that are FMI Booleans: the MIT motors' ``enable`` (the model takes it as a number,
    on above 0.5; the FMU as true/false, stored as 1/0)."""
    names = {v.name for v in model.inputs}
    return {f"{m}.enable" for m, (kind, _) in model.motors.items()
            if kind == "mit" and f"{m}.enable" in names}


def _symbolic_outputs(model: PlantModel):
    """(x, u, p, y): the model's outputs as one SX expression in fresh symbols."""
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    p = ca.SX.sym("p", model.np)
    y = model.output_fn(x, u, p)
    return x, u, p, y if isinstance(y, ca.SX) else ca.SX(y)


def _parameter_only_outputs(model: PlantModel) -> dict[str, set[str]]:
    """Outputs that depend on neither the state nor the inputs -> the parameters they read."""
    x, u, p, y = _symbolic_outputs(model)
    out = {}
    for k, v in enumerate(model.outputs):
        e = y[k]
        if not ca.depends_on(e, ca.vertcat(x, u)):
            out[v.name] = {par.name for i, par in enumerate(model.parameters)
                           if ca.depends_on(e, p[i])}
    return out


def _with_source(description: str, source: str) -> str:
    """The parameter's description followed by its provenance (paper place or reasoning)."""
    if description and source:
        return f"{description} [{source}]"
    return description or source


def default_step_function(model: PlantModel, scheme: str = DEFAULT_SCHEME) -> ca.Function:
    """One step of ``scheme`` for ``model``: ``(x, u, p, h) -> x_next`` from
    ``m03_plant.integrators`` (the single home of the integration schemes)."""
    from .integrators import make_step_function
    return make_step_function(model, method=scheme, substeps=1)


def output_dependencies(model: PlantModel) -> dict[str, tuple[str, ...]]:
    """For each output, the inputs it depends on structurally (direct feedthrough), from the
    sparsity of d output_fn / d u. Outputs that depend only on the state map to ()."""
    x, u, p, y = _symbolic_outputs(model)
    jac = ca.jacobian(y, u).sparsity()
    deps: dict[str, list[str]] = {v.name: [] for v in model.outputs}
    for row, col in zip(*jac.get_triplet()):
        deps[model.outputs[row].name].append(model.inputs[col].name)
    return {k: tuple(v) for k, v in deps.items()}


def _c_double(value: float | None, unbounded: str) -> str:
    if value is None:
        return unbounded
    if not math.isfinite(value):
        return "INFINITY" if value > 0 else "-INFINITY"
    return repr(float(value))


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _core_functions(model: PlantModel, step: ca.Function) -> list[ca.Function]:
    """The core functions under their C names, re-expressed in SX so that they are
    generated as one flat, allocation-free C function each."""
    ident = model.name
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    p = ca.SX.sym("p", model.np)
    h = ca.SX.sym("h")
    # cse: identical subexpressions computed once (11% fewer instructions in M03's step, 22% in
    # its outputs); the same operations on the same operands, so the same numbers.
    opts = {"cse": True}
    return [
        ca.Function(f"{ident}_step", [x, u, p, h], [step(x, u, p, h)], ["x", "u", "p", "h"],
                    ["x_next"], opts),
        ca.Function(f"{ident}_outputs", [x, u, p], [model.output_fn(x, u, p)], ["x", "u", "p"],
                    ["y"], opts),
        ca.Function(f"{ident}_initial_state", [p], [model.initial_state(p)], ["p"], ["x0"], opts),
        ca.Function(f"{ident}_initial_residual", [p], [_initial_residual(model, p)], ["p"], ["r"],
                    opts),
        ca.Function(f"{ident}_start_mass_matrix", [p], [_start_mass_matrix(model, p)], ["p"],
                    ["M"], opts),
        ca.Function(f"{ident}_derived", [p], [_derived(model, p)], ["p"], ["d"], opts),
    ]


def _derived(model: PlantModel, p: ca.SX) -> ca.SX:
    """The model's derived quantities (``PlantModel.derived``) as SX in p; the glue checks each
    against its minimum at exitInitializationMode. They must depend on fixed parameters only
    (a tunable one could break them after that check): ValueError naming both otherwise."""
    f = model.functions.get("derived")
    if f is None or not model.derived:
        return ca.SX(1, 1)                     # a placeholder entry, MODEL_N_DERIVED = 0
    d = ca.SX(f(p))
    for i, par in enumerate(model.parameters):
        if par.variability == "tunable":
            for k, q in enumerate(model.derived):
                if ca.depends_on(d[k], p[i]):
                    raise ValueError(f"model {model.name!r}: derived quantity {q.name} depends on "
                                     f"the tunable parameter {par.name}; make it fixed")
    return d


def mass_matrix_size(model: PlantModel) -> int:
    """Number of generalised coordinates whose mass matrix the FMU checks at initialisation
    (0 when the model provides no ``functions["mass_matrix"]``)."""
    return len(model.coordinates) if "mass_matrix" in model.functions else 0


def _start_mass_matrix(model: PlantModel, p: ca.SX) -> ca.SX:
    """The dense mass matrix M(q0(p), p) at the initial state (column-major in C; empty when the
    model has none): the glue refuses parameters for which it is not positive definite (a
    negative mass or inertia), which no per-parameter range can express."""
    nq = mass_matrix_size(model)
    if nq == 0:
        return ca.SX(0, 0)
    q0 = model.initial_state(p)[:nq]
    return ca.densify(ca.SX(model.functions["mass_matrix"](q0, p)))


#: Largest static residual (generalised-force units) of x0(p) the glue accepts without a warning
#: at the end of initialisation; the builder's own convergence threshold.
INITIAL_RESIDUAL_TOLERANCE = 1e-6


def _initial_residual(model: PlantModel, p: ca.SX) -> ca.SX:
    """max |static residual| of ``initial_state(p)`` when the model provides it
    (``functions["initial_residual"]``, inf when no static solution was found and the start is
    only the guessed pose), else 0 (a start the model defines without solving anything)."""
    f = model.functions.get("initial_residual")
    if f is None:
        return ca.SX(0)
    return f(p)


def generate_sources(model: PlantModel, out_dir: Path | str, *, scheme: str = DEFAULT_SCHEME,
                     substep: float = DEFAULT_SUBSTEP,
                     step_function: ca.Function | None = None) -> GeneratedModel:
    """Writes the model's generated C files into ``out_dir`` and returns what was written.

    ``step_function`` (``(x, u, p, h) -> x_next``) overrides the scheme's step from
    ``m03_plant.integrators``; ``scheme`` then only names it in the FMU's description.
    """
    ident = model.name
    if not ident.isidentifier() or not ident.isascii():
        raise ValueError(f"model name {ident!r} is not a C identifier (it is the FMU's "
                         f"modelIdentifier)")
    if not (substep > 0 and math.isfinite(substep)):
        raise ValueError(f"substep must be positive and finite, got {substep}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    step = step_function if step_function is not None else default_step_function(model, scheme)
    _check_signature(model, step)
    functions = _core_functions(model, step)

    core = f"{ident}_core"
    cg = ca.CodeGenerator(f"{core}.c", {"with_header": True, "with_export": False,
                                        "casadi_real": "double", "casadi_int": "long long int",
                                        "verbose": False})
    for f in functions:
        cg.add(f)
    cg.generate(str(out_dir) + "/")
    core_c = (out_dir / f"{core}.c").read_text()

    variables = fmu_variables(model, substep)
    token = _instantiation_token(core_c, variables)

    sz_arg = max(4, *(f.sz_arg() for f in functions))
    sz_res = max(f.sz_res() for f in functions)
    sz_iw = max(f.sz_iw() for f in functions)
    sz_w = max(f.sz_w() for f in functions)

    config = f"""/* Generated by m03_plant.codegen for model {ident}: do not edit. */
#ifndef config_h
#define config_h

#define MODEL_IDENTIFIER {ident}
#define INSTANTIATION_TOKEN "{token}"

#define NX {model.nx}
#define NU {model.nu}
#define NP {model.np}
#define NY {model.ny}
#define N_VARIABLES {len(variables)}

#include "{core}.h"
#define MODEL_STEP          {ident}_step
#define MODEL_OUTPUTS       {ident}_outputs
#define MODEL_INITIAL_STATE {ident}_initial_state
#define MODEL_INITIAL_RESIDUAL {ident}_initial_residual
#define MODEL_INITIAL_RESIDUAL_TOLERANCE {INITIAL_RESIDUAL_TOLERANCE!r}
#define MODEL_START_MASS_MATRIX {ident}_start_mass_matrix
#define MODEL_NQ {mass_matrix_size(model)}  /* size of its output; 0: no check */
#define MODEL_DERIVED {ident}_derived
#define MODEL_N_DERIVED {len(model.derived)}  /* derived quantities checked at initialisation */
#define MODEL_SZ_ARG {sz_arg}
#define MODEL_SZ_RES {sz_res}
#define MODEL_SZ_IW  {sz_iw}
#define MODEL_SZ_W   {sz_w}

#endif /* config_h */
"""
    (out_dir / "config.h").write_text(config)

    rows = []
    for v in variables:
        variability = {"fixed": "Fixed", "tunable": "Tunable",
                       "constant": "Constant"}.get(v.variability, "Continuous")
        rows.append(f"    {{{_c_string(v.name)}, {_C_STORAGE[v.storage]}, {variability}, {v.index}, "
                    f"{_c_double(v.start, '0.0')}, {_c_double(v.min, '-INFINITY')}, "
                    f"{_c_double(v.max, 'INFINITY')}, Type{v.type}}},  /* vr {v.vr} */")
    table = (f"/* Generated by m03_plant.codegen for model {ident}: do not edit. */\n"
             "#include <math.h>\n\n#include \"model.h\"\n\n"
             "const VariableInfo modelVariables[N_VARIABLES] = {\n"
             "    /* name, storage, variability, index, start, min, max, type */\n"
             + "\n".join(rows) + "\n};\n"
             + _derived_table(model))
    (out_dir / "model_variables.c").write_text(table)

    return GeneratedModel(identifier=ident, token=token, scheme=scheme, substep=substep,
                          variables=variables,
                          files=(f"{core}.c", f"{core}.h", "config.h", "model_variables.c"),
                          output_dependencies=output_dependencies(model))


def _derived_table(model: PlantModel) -> str:
    """C table of the derived quantities (name, unit, description, min, strict), in the order of
    ``<id>_derived``'s output; one placeholder row when there are none."""
    rows = [f"    {{{_c_string(d.name)}, {_c_string(d.unit)}, {_c_string(d.description)}, "
            f"{_c_double(d.min, '0.0')}, {int(d.strict)}}}," for d in model.derived]
    if not rows:
        rows = ['    {"", "", "", 0.0, 0},  /* none */']
    return ("\nconst DerivedInfo modelDerived[MODEL_N_DERIVED > 0 ? MODEL_N_DERIVED : 1] = {\n"
            "    /* name, unit, description, min, strict */\n" + "\n".join(rows) + "\n};\n")


def _check_signature(model: PlantModel, step: ca.Function) -> None:
    expected = [(model.nx, 1), (model.nu, 1), (model.np, 1), (1, 1)]
    got = [(step.size1_in(i), step.size2_in(i)) for i in range(step.n_in())]
    if step.n_in() != 4 or got != expected or step.n_out() < 1 or \
            (step.size1_out(0), step.size2_out(0)) != (model.nx, 1):
        raise ValueError(f"step function for {model.name!r} must map (x[{model.nx}], "
                         f"u[{model.nu}], p[{model.np}], h) -> x_next[{model.nx}]; got {step}")


def _instantiation_token(core_c: str, variables: tuple[FmuVariable, ...]) -> str:
    """A GUID-shaped digest of the generated core and the variable table: equal sources give
    equal tokens (deterministic builds), any change of the model gives a new one."""
    digest = hashlib.sha256()
    digest.update(core_c.encode())
    for v in variables:
        digest.update(repr(v).encode())
    hx = digest.hexdigest()
    return "{" + f"{hx[0:8]}-{hx[8:12]}-{hx[12:16]}-{hx[16:20]}-{hx[20:32]}" + "}"
