"""The estimators, behind one shape (``base.Estimator``) and one registry.

A new estimator is a module with an ``@register``-ed subclass of ``Estimator`` and one
import line here; nothing outside this package names an estimator.
"""

# each registers itself; the order here is the order of the --algorithm choices
from pipeline.estimators import parametric  # noqa: F401, I001
from pipeline.estimators import nonparametric  # noqa: F401
from pipeline.estimators import time_robust  # noqa: F401
from pipeline.estimators.base import (
    ESTIMATORS,
    EstimateTables,
    EstimationError,
    Estimator,
    estimator_class,
    make_estimator,
    register,
)

__all__ = ["ESTIMATORS", "EstimateTables", "EstimationError", "Estimator", "estimator_class", "make_estimator",
           "register"]
