"""The estimators, behind one interface (see base.py). A new one is a module and a line here."""

from pipeline.estimators.nonparametric import NonparametricEstimator
from pipeline.estimators.parametric import ParametricEstimator
from pipeline.estimators.time_robust import TimeRobustEstimator

ESTIMATORS = {
    ParametricEstimator.name: ParametricEstimator,
    NonparametricEstimator.name: NonparametricEstimator,
    TimeRobustEstimator.name: TimeRobustEstimator,
}


def make_estimator(name: str, config, *, terms=("range", "azimuth"), variant="nonlinear", progress=None):
    """The estimator ``name`` configured from the run's configuration."""
    if name == ParametricEstimator.name:
        return ParametricEstimator(terms=terms, variant=variant, config=config.parametric, gauge=config.gauge, progress=progress)
    if name == NonparametricEstimator.name:
        return NonparametricEstimator(config=config.nonparametric, gauge=config.gauge, progress=progress)
    if name == TimeRobustEstimator.name:
        return TimeRobustEstimator(
            config=config.nonparametric, time_robust=config.time_robust, gauge=config.gauge, progress=progress
        )
    from pipeline.estimators.base import EstimationError

    raise EstimationError(f"algorithm {name!r} is not available; choose from {', '.join(ESTIMATORS)}")
