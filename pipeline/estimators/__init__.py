"""The estimators, behind one interface (see base.py). A new one is a module and a line here."""

from pipeline.estimators.nonparametric import NonparametricEstimator
from pipeline.estimators.parametric import ParametricEstimator

ESTIMATORS = {
    ParametricEstimator.name: ParametricEstimator,
    NonparametricEstimator.name: NonparametricEstimator,
}


def make_estimator(name: str, config, *, terms=("range", "azimuth"), variant="nonlinear", progress=None):
    """The estimator ``name`` configured from the run's configuration."""
    if name == ParametricEstimator.name:
        return ParametricEstimator(terms=terms, variant=variant, config=config.parametric, gauge=config.gauge, progress=progress)
    if name == NonparametricEstimator.name:
        return NonparametricEstimator(config=config.nonparametric, gauge=config.gauge, progress=progress)
    from pipeline.estimators.base import EstimationError

    raise EstimationError(f"algorithm {name!r} is not available; choose from {', '.join(ESTIMATORS)}")
