"""camplat-ident: adaptive identification of motorised camera platform axes.

Implements the pipeline of "Adaptive State Space Control of a Camera Platform for an Autonomous
Ground Vehicle" (RLS with covariance modification, resetting and projection, an input filter, a
Kalman filter for the disturbance torque and the adaptive state-space control law), as an online
object and as a batch replay over logs that share one compiled per-sample step.
"""

from typing import TYPE_CHECKING

from camplat_ident.errors import CamplatError, DataError, OptionError

# Everything else loads when first used: the estimator's modules bring numba (and compile),
# the analysis brings scipy, the MCAP readers and matplotlib. ``import camplat_ident`` (and the
# command line's --help) stays light.
_LAZY = {
    "AxisConstants": "camplat_ident.model",
    "OffsetModel": "camplat_ident.model",
    "PlantParams": "camplat_ident.model",
    "RegressionForm": "camplat_ident.model",
    "params_from_theta": "camplat_ident.model",
    "theta_from_params": "camplat_ident.model",
    "Counters": "camplat_ident.online",
    "Estimate": "camplat_ident.online",
    "OnlineEstimator": "camplat_ident.online",
    "ReplayResult": "camplat_ident.online",
    "replay": "camplat_ident.online",
    "BoundsOptions": "camplat_ident.options",
    "ControlOptions": "camplat_ident.options",
    "EstimatorOptions": "camplat_ident.options",
    "FilterOptions": "camplat_ident.options",
    "GateOptions": "camplat_ident.options",
    "KalmanOptions": "camplat_ident.options",
    "ResetOptions": "camplat_ident.options",
    "RlsOptions": "camplat_ident.options",
    "AnalysisResult": "camplat_ident.results",
    "AnalyzeOptions": "camplat_ident.pipeline.options",
    "analyze_logs": "camplat_ident.pipeline",
    "load_log": "camplat_ident.pipeline",
}


def __getattr__(name: str) -> object:
    """A public name of the package, imported from its module when first used."""
    module = _LAZY.get(name)
    if module is None:
        msg = f"module 'camplat_ident' has no attribute {name!r}"
        raise AttributeError(msg)
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


if TYPE_CHECKING:  # the static view of the lazy names
    from camplat_ident.model import (
        AxisConstants,
        OffsetModel,
        PlantParams,
        RegressionForm,
        params_from_theta,
        theta_from_params,
    )
    from camplat_ident.online import Counters, Estimate, OnlineEstimator, ReplayResult, replay
    from camplat_ident.options import (
        BoundsOptions,
        ControlOptions,
        EstimatorOptions,
        FilterOptions,
        GateOptions,
        KalmanOptions,
        ResetOptions,
        RlsOptions,
    )
    from camplat_ident.pipeline import analyze_logs, load_log
    from camplat_ident.pipeline.options import AnalyzeOptions
    from camplat_ident.results import AnalysisResult

# the one place of the version (pyproject.toml reads it): importlib.metadata would cost more
# than the rest of ``import camplat_ident`` and of --version
__version__ = "0.1.0"

__all__ = [  # noqa: RUF022 (the analysis API last, as it loads on use)
    "AxisConstants",
    "BoundsOptions",
    "CamplatError",
    "ControlOptions",
    "Counters",
    "DataError",
    "Estimate",
    "EstimatorOptions",
    "FilterOptions",
    "GateOptions",
    "KalmanOptions",
    "OffsetModel",
    "OnlineEstimator",
    "OptionError",
    "PlantParams",
    "RegressionForm",
    "ReplayResult",
    "ResetOptions",
    "RlsOptions",
    "__version__",
    "params_from_theta",
    "replay",
    "theta_from_params",
    "AnalysisResult",
    "AnalyzeOptions",
    "analyze_logs",
    "load_log",
]
