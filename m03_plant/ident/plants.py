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
