"""Exceptions of ccbf-env: one root, each also a built-in so callers can catch either."""

from __future__ import annotations


class CCBFError(Exception):
    """Root of every error raised by ccbf-env."""


class ConfigError(CCBFError, ValueError):
    """A scenario, shield configuration or argument is invalid; the message names the field."""


class ActionError(CCBFError, ValueError):
    """An action passed to ``step`` is invalid; the message names the agent and the problem."""


class DependencyNotInstalled(CCBFError, ImportError):
    """An optional dependency is missing; the message names the extra to install."""


class ShieldWarning(CCBFError, UserWarning):
    """The shield could not certify a step (fallback or round cap); warned once per episode."""
