"""Backends by URI scheme (see :mod:`bridge.backends.base`)."""

from .base import (
    Backend,
    BackendBase,
    BackendError,
    Estimator,
    IdentityEstimator,
    LinkHealth,
    Observation,
    VehicleStatus,
    available_schemes,
    create_backend,
    register_backend,
)

__all__ = [
    "Backend",
    "BackendBase",
    "BackendError",
    "Estimator",
    "IdentityEstimator",
    "LinkHealth",
    "Observation",
    "VehicleStatus",
    "available_schemes",
    "create_backend",
    "register_backend",
]
