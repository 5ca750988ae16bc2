"""Backends by URI scheme (see :mod:`bridge.backends.base`)."""

from .base import (
    Backend,
    BackendError,
    Estimator,
    IdentityEstimator,
    LinkHealth,
    Observation,
    available_schemes,
    create_backend,
    register_backend,
)

__all__ = [
    "Backend",
    "BackendError",
    "Estimator",
    "IdentityEstimator",
    "LinkHealth",
    "Observation",
    "available_schemes",
    "create_backend",
    "register_backend",
]
