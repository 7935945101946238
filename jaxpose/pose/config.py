"""Settings of the pose stage (RANSAC PnP initialisation and SA-LMPE).

Defaults are the authors' (conventions.md, "The authors' settings") except where the
paper's text and their code disagree: then the paper wins and the code's choice is a
setting (``huber_scale``, ``confidence_gate``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from jaxpose.errors import JaxposeInputError


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    # RANSAC PnP initialisation.
    conf_threshold: float = 0.23
    ransac_reproj_px: float = 3.0
    ransac_iterations: int = 1000
    ransac_confidence: float = 0.999
    # Algorithm 1 schedule.
    delta0: float = 5.0
    eps0: float = 50.0
    delta_min: float = 1.0
    eps_min: float = 4.0
    lambda_delta: float = 0.7
    lambda_eps: float = 0.7
    t_max: int = 10
    # The authors' code drops a point only if it is also unconfident; the paper does not.
    confidence_gate: bool = False
    gate_confidence: float = 0.8
    # "delta": Ceres HuberLoss(delta), quadratic up to delta px (the paper's L_delta).
    # "delta_squared": HuberLoss(delta^2), quadratic up to delta^2 px (the authors' code).
    huber_scale: Literal["delta", "delta_squared"] = "delta"
    # Weight each point's loss by its heatmap confidence (not in the paper).
    confidence_weighting: bool = False
    # Levenberg-Marquardt.
    max_lm_steps: int = 20
    rtol: float = 1e-10
    atol: float = 1e-10
    dtype: Literal["float64", "float32"] = "float64"
    # "implicit": optimistix ImplicitAdjoint (differentiate the optimality condition of
    # the final round); "unrolled": RecursiveCheckpointAdjoint through every LM step.
    adjoint: Literal["implicit", "unrolled"] = "implicit"

    def __post_init__(self):
        choices = {
            "huber_scale": ("delta", "delta_squared"),
            "dtype": ("float64", "float32"),
            "adjoint": ("implicit", "unrolled"),
        }
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise JaxposeInputError(f"pose.{key} must be one of {allowed}, got {getattr(self, key)!r}")
        positive = ("delta0", "eps0", "delta_min", "eps_min", "ransac_reproj_px", "rtol", "atol")
        for key in positive:
            if not getattr(self, key) > 0:
                raise JaxposeInputError(f"pose.{key} must be > 0, got {getattr(self, key)!r}")
        for key in ("lambda_delta", "lambda_eps"):
            if not 0 < getattr(self, key) <= 1:
                raise JaxposeInputError(f"pose.{key} must be in (0, 1], got {getattr(self, key)!r}")
        for key in ("t_max", "max_lm_steps", "ransac_iterations"):
            if not getattr(self, key) >= 1:
                raise JaxposeInputError(f"pose.{key} must be >= 1, got {getattr(self, key)!r}")


    @classmethod
    def from_dict(cls, values: dict, where: str = "pose") -> "RefineConfig":
        """A config from plain (YAML) values; unknown keys and wrong types are errors."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(fields))
        if unknown:
            raise JaxposeInputError(
                f"{where}: unknown key(s) {unknown}; valid keys: {', '.join(fields)}"
            )
        return cls(**{k: _coerce(f"{where}.{k}", v, getattr(cls, k)) for k, v in values.items()})


def _coerce(name: str, value, default):
    """``value`` as the type of the field's default (YAML gives ints for floats like 5)."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    else:
        ok = isinstance(value, str)
    if not ok:
        raise JaxposeInputError(f"{name} must be a {type(default).__name__}, got {value!r}")
    return value
