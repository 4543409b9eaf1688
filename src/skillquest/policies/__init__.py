"""Policies: one module per policy behind the interface in `base`."""

from skillquest.policies.base import Policy

__all__ = ["Policy"]
