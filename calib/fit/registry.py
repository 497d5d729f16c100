"""The model registry: name -> model instance (the built-ins, plus any registered)."""

from __future__ import annotations

from calib.errors import InvalidInputError
from calib.fit.model import Model

__all__ = ["register_model", "unregister_model", "get_model", "model_names", "MIN_PAIRS"]

_REGISTRY: dict[str, Model] = {}
#: Fewest pairs each registered model can be fitted from (kept in step with the registry).
MIN_PAIRS: dict[str, int] = {}


def register_model(model: Model, *, replace: bool = False) -> Model:
    """Make ``model`` available as ``fit(..., model=model.name)``; returns it.

    Raises
    ------
    InvalidInputError
        Not a :class:`~calib.fit.model.Model` instance, no name, or the name is
        taken (pass ``replace=True`` to replace it).
    """
    if not isinstance(model, Model):
        raise InvalidInputError(
            f"register_model takes a Model instance, got {type(model).__name__}"
        )
    if not model.name or not model.param_names or model.min_pairs < 1:
        raise InvalidInputError(
            f"model {type(model).__name__} must set name, param_names and min_pairs"
        )
    if len(model.param_units) != len(model.param_names):
        raise InvalidInputError(
            f"model {model.name!r}: param_units must give one unit per parameter "
            f"({len(model.param_names)}), got {len(model.param_units)}"
        )
    if model.name in _REGISTRY and not replace:
        raise InvalidInputError(f"a model named {model.name!r} is already registered")
    _REGISTRY[model.name] = model
    MIN_PAIRS[model.name] = model.min_pairs
    return model


def unregister_model(name: str) -> None:
    """Remove a registered model (a test's toy model, say)."""
    _REGISTRY.pop(name, None)
    MIN_PAIRS.pop(name, None)


def model_names() -> tuple[str, ...]:
    """Names of the registered models, in registration order."""
    return tuple(_REGISTRY)


def get_model(model: str | Model) -> Model:
    """The registered model of that name (a Model instance is returned as it is).

    Raises
    ------
    InvalidInputError
        No model of that name.
    """
    if isinstance(model, Model):
        return model
    try:
        return _REGISTRY[model]
    except (KeyError, TypeError):
        raise InvalidInputError(
            f"unknown model {model!r}; expected one of {', '.join(_REGISTRY)}"
        ) from None


def complexity(model: Model) -> tuple[int, int]:
    """Sort key, simplest first: number of parameters, then registration order."""
    names = list(_REGISTRY)
    return model.k, names.index(model.name) if model.name in names else len(names)
