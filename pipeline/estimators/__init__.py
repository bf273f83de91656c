"""The estimators, behind one interface (see base.py). A new one is a module and a line here."""

from pipeline.estimators.parametric import ParametricEstimator

ESTIMATORS = {
    ParametricEstimator.name: ParametricEstimator,
}
