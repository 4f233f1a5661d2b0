"""Surrogate models, model quality, boundary models and model files.

Regressors (scikit-learn estimators): :class:`GaussianProcessSurrogate`,
:class:`PolynomialSurrogate`, :class:`RBFSurrogate`; choice by cross-validated error
(:func:`select_model`); quality figures (:func:`assess`); boundaries
(:class:`ConvexHullBoundary`, :class:`OperatingPointHulls`, :class:`FeasibilityClassifier`);
files (:func:`save_model`, :func:`load_model`).
"""

from calibrate.models.base import NotFittedModelError, Surrogate
from calibrate.models.boundary import (
    ConvexHullBoundary,
    FeasibilityClassifier,
    OperatingPointHulls,
)
from calibrate.models.gp import GaussianProcessSurrogate
from calibrate.models.persist import load_model, save_model
from calibrate.models.poly import PolynomialSurrogate
from calibrate.models.quality import Quality, assess, kfold_predict, refit_without_outliers
from calibrate.models.rbf import RBFSurrogate
from calibrate.models.selection import MODEL_CLASSES, make_model, select_model
from calibrate.models.transforms import OutputTransform

__all__ = [
    "MODEL_CLASSES",
    "ConvexHullBoundary",
    "FeasibilityClassifier",
    "GaussianProcessSurrogate",
    "NotFittedModelError",
    "OperatingPointHulls",
    "OutputTransform",
    "PolynomialSurrogate",
    "Quality",
    "RBFSurrogate",
    "Surrogate",
    "assess",
    "kfold_predict",
    "load_model",
    "make_model",
    "refit_without_outliers",
    "save_model",
    "select_model",
]
