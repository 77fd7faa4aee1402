"""Where the loop gets its plant: a framework plant by name, or a user's own model file.

**A user's model file** is a Python file that defines::

    def build(params=None, effects=()) -> m03_plant.framework.PlantModel

``params`` is what ``--params`` gave (a path, or None), ``effects`` a list of
``m03_plant.effects.EffectSpec``. A model assembled with ``m03_plant.builder.PlantBuilder`` gets
the effect hooks for free (and lists them in ``PlantModel.hook_points``); a model written directly
in CasADi may ignore ``effects`` — then the loop has no candidates and only fits and reports the
residual. Optionally the file defines ``CANDIDATES = [("effect_name", "where"), ...]`` to restrict
the candidates.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

from ..framework import PlantModel
from .errors import PlantError
from .loop import Candidate


class PlantSource:
    """Builds the plant with a list of (effect, where) and lists the candidate effects."""

    def __init__(self, plant: str, params: str | None = None):
        self.plant = plant
        self.params = params
        self._cache: dict[tuple, PlantModel] = {}
        self._restrict = None
        self.notes: list[str] = []
        self.equivalent: dict[str, float] = {}
        if plant.endswith(".py") or Path(plant).is_file():
            path = Path(plant)
            if not path.is_file():
                raise PlantError(f"model file {plant} not found")
            spec = importlib.util.spec_from_file_location(f"m03_user_model_{path.stem}", path)
            mod = importlib.util.module_from_spec(spec)
            try:
                spec.loader.exec_module(mod)
            except Exception as e:  # noqa: BLE001 - the user's file: say what went wrong
                raise PlantError(f"model file {plant}: cannot be imported: {type(e).__name__}: {e}") from e
            if not callable(getattr(mod, "build", None)):
                raise PlantError(f"model file {plant}: defines no build(params=None, effects=()) "
                                 f"function returning a PlantModel")
            self._builder = lambda effects: mod.build(params, effects)
            self._restrict = getattr(mod, "CANDIDATES", None)
            self.name = path.stem
        else:
            from .. import models

            if plant not in models.MODELS:
                raise PlantError(f"unknown plant {plant!r}; framework plants: {', '.join(models.MODELS)}, "
                                 f"or give a model file (.py)")
            self._builder = lambda effects: models.build(plant, params, effects)
            self.name = plant
            if plant == "double_pendulum" and params is not None:
                self._base_parameters(params)

    def _base_parameters(self, params) -> None:
        """A double-pendulum set that is consistent only as base parameters (identified sets often
        are: I2 < m2*r2^2, so the derived inertia about link 2's COM is negative) is re-expressed
        in equivalent physical parameters: the dynamics depend on the masses, COM distances and
        inertias only through I1 + m2*l1^2, m1*r1 + m2*l1, I2 and m2*r2 (DESIGN: the planar
        tree's mass matrix and gravity), so link 2's mass is raised to m2' = (m2*r2)^2 / I2 (its
        COM inertia becomes 0) with r2' = m2*r2/m2', and link 1's I1 and r1 absorb the change
        (I1' = I1 - (m2' - m2)*l1^2, r1' = r1 - (m2' - m2)*l1/m1); link 1 the same way when it
        is the one inconsistent. The same dynamics, a physical parameter set; a note and a
        warning say what was changed."""
        import warnings

        from .. import models
        from ..params import ParameterError, resolve_params

        try:
            models.build("double_pendulum", params)
            return
        except ParameterError as e:
            if "inertia_com" not in str(e):
                return
            why = str(e)
        pf = resolve_params("double_pendulum", params)
        v = pf.values()
        m1, r1, I1, l1 = v["link1_mass"], v["link1_com"], v["link1_inertia_joint"], v["link1_length"]
        m2, r2, I2 = v["link2_mass"], v["link2_com"], v["link2_inertia_joint"]
        new = {}
        if I2 < m2 * r2 ** 2 and I2 > 0:
            m2n = (m2 * r2) ** 2 / I2 * (1 + 1e-9)   # COM inertia ~0, not below
            new.update(link2_mass=m2n, link2_com=m2 * r2 / m2n)
            I1 = I1 - (m2n - m2) * l1 ** 2
            r1 = r1 - (m2n - m2) * l1 / m1
            new.update(link1_inertia_joint=I1, link1_com=r1)
        if I1 < m1 * r1 ** 2 and I1 > 0:
            m1n = (m1 * r1) ** 2 / I1 * (1 + 1e-9)
            new.update(link1_mass=m1n, link1_com=m1 * r1 / m1n)
        try:
            pf2 = pf.with_overrides(new, origin=f"{pf.path} (re-expressed)")
            models.build("double_pendulum", pf2)
        except (ParameterError, KeyError, ValueError):
            return   # not a base-parameter case this re-expression fixes: the build reports it
        msg = (f"parameter set {pf.path} is consistent only as base parameters ({why.split(': ')[-1]}); "
               "re-expressed in equivalent physical parameters with the same dynamics (I1 + m2 l1^2, "
               "m1 r1 + m2 l1, I2, m2 r2 unchanged): "
               + ", ".join(f"{k} {v[k]:.6g} -> {x:.6g}" for k, x in new.items()))
        warnings.warn(msg, UserWarning, stacklevel=3)
        self.notes.append(msg)
        self.equivalent = new
        self._builder = lambda effects: models.build("double_pendulum", pf2, effects)

    def build(self, effects) -> PlantModel:
        """The plant with ``effects`` = [(effect, where), ...] switched on (cached)."""
        from ..effects import EffectSpec

        key = tuple(tuple(e) for e in effects)
        if key not in self._cache:
            specs = [EffectSpec(e, w) for e, w in key]
            model = self._builder(specs)
            if not isinstance(model, PlantModel):
                raise PlantError(f"{self.plant}: build() returned {type(model).__name__}, not a PlantModel")
            self._cache[key] = model
        return self._cache[key]

    def candidates(self, model: PlantModel, measured_coords: set[str] | None = None) -> list[Candidate]:
        """Every registered effect at every place of its hook in ``model.hook_points``.

        ``measured_coords``: coordinates whose acceleration the data shows; generalised-force
        effects elsewhere cannot change any residual and are left out."""
        from ..effects import get_effect, known_effects

        out = []
        hp = getattr(model, "hook_points", {}) or {}
        present = {pp.name for pp in model.parameters}
        for name in known_effects():
            eff = get_effect(name)
            for where in hp.get(eff.hook, ()):
                if eff.hook == "generalized_force" and measured_coords is not None and where not in measured_coords:
                    continue
                if self._restrict is not None and (name, where) not in {tuple(c) for c in self._restrict}:
                    continue
                if any(n.startswith(f"{where}.{name}.") for n in present):
                    continue   # already in the model (declared, e.g. by the parameter file)
                rep = tuple((g, where) for g in getattr(eff, "generalises", ()))
                out.append(Candidate(name, where, rep))
        return out

    @staticmethod
    def effect_info(effect: str, where: str) -> tuple[set[str], list[dict[str, float]]]:
        """(full names of the effect's parameters that identification keeps fixed, extra start
        values by full parameter name) of ``effect`` at ``where``."""
        from ..effects import get_effect

        eff = get_effect(effect)
        fixed = {f"{where}.{effect}.{ep.name}" for ep in eff.params if not getattr(ep, "identify", True)}
        starts = [{f"{where}.{effect}.{k}": float(v) for k, v in s.items()}
                  for s in getattr(eff, "starts", ())]
        return fixed, starts
