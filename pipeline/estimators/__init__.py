"""The estimators, behind one shape (``base.Estimator``) and one registry.

A new estimator is a module with an ``@register``-ed subclass of ``Estimator`` and one
import line here; nothing outside this package names an estimator. An estimator in
another package registers itself through the entry point group
``radar_bias.estimators`` (``name = "module:Class"``), loaded here.
"""

import logging
from importlib.metadata import entry_points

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


def _load_plugins() -> None:
    for point in entry_points(group="radar_bias.estimators"):
        try:
            register(point.load())
        except Exception as exc:  # a broken plugin must not take the command line down with it
            logging.getLogger(__name__).warning("estimator plugin %s not loaded: %s", point.value, exc)


_load_plugins()
