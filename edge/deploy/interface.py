"""What an app needs of a model: the inputs and outputs it was written against, and the check that a
newly flashed model still offers them (names, shapes, feature names, units, class labels; normalisation
and precision may change)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from edge.bundle import TensorSpec


@dataclass(frozen=True)
class TensorNeed:
    """One input or output the app relies on. ``None`` fields are not checked."""

    name: str
    shape: tuple[int, ...]
    feature_names: tuple[str, ...] | None = None
    units: tuple[str, ...] | None = None
    class_labels: tuple[str, ...] | None = None

    @classmethod
    def of(cls, spec: TensorSpec) -> "TensorNeed":
        return cls(spec.name, tuple(spec.shape), spec.feature_names, spec.units, spec.class_labels)


@dataclass(frozen=True)
class ModelInterface:
    """The inputs and outputs an app was written against (normalisation and precision may change).

    Example::

        need = ModelInterface.of(model)            # what the running model offers
        problems = need.problems(candidate)        # [] when the candidate can replace it
    """

    inputs: tuple[TensorNeed, ...]
    outputs: tuple[TensorNeed, ...]

    @classmethod
    def of(cls, model: Any) -> "ModelInterface":
        return cls(tuple(TensorNeed.of(s) for s in model.inputs), tuple(TensorNeed.of(s) for s in model.outputs))

    def problems(self, model: Any) -> list[str]:
        found = []
        for kind, needs, specs in (("input", self.inputs, model.inputs), ("output", self.outputs, model.outputs)):
            names = [s.name for s in specs]
            if names != [n.name for n in needs]:
                found.append(f"{kind}s: the app needs {[n.name for n in needs]} in this order, the model has {names}")
                continue
            for need, spec in zip(needs, specs, strict=True):
                if tuple(spec.shape) != need.shape:
                    found.append(f"{kind} {need.name!r}: shape {list(need.shape)} needed, the model has "
                                 f"{list(spec.shape)}")
                for attr in ("feature_names", "units", "class_labels"):
                    want, have = getattr(need, attr), getattr(spec, attr)
                    if want is not None and tuple(have or ()) != tuple(want):
                        found.append(f"{kind} {need.name!r}: {attr} {list(want)} needed, the model has "
                                     f"{list(have) if have else None}")
        return found
