"""camplat-ident: adaptive identification of motorised camera platform axes.

Implements the pipeline of "Adaptive State Space Control of a Camera Platform for an Autonomous
Ground Vehicle" (RLS with covariance modification, resetting and projection, an input filter, a
Kalman filter for the disturbance torque and the adaptive state-space control law), as an online
object and as a batch replay over logs that share one compiled per-sample step.
"""

from importlib import metadata as _metadata

from camplat_ident.errors import CamplatError, DataError, OptionError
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

_PIPELINE = ("AnalysisResult", "AnalyzeOptions", "analyze_logs", "load_log")


def __getattr__(name: str) -> object:
    """The analysis API (:mod:`camplat_ident.pipeline`), imported when first used: it brings
    the MCAP readers, scipy and the figures, which the online estimator does not need."""
    if name in _PIPELINE:
        from camplat_ident import pipeline

        return getattr(pipeline, name)
    msg = f"module 'camplat_ident' has no attribute {name!r}"
    raise AttributeError(msg)


try:
    __version__ = _metadata.version("camplat-ident")
except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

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
