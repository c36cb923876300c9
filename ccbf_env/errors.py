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


TORCH_CPU = "pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"
"""The CPU build of the tested torch (a plain torch requirement pulls a multi-GB CUDA build)."""

INSTALL_COMMANDS = {
    # ccbf-env is installed from a clone (it is on no package index): run these in it
    "render": 'pip install -e ".[render]"',
    "train": f'{TORCH_CPU} && pip install -e ".[train]"',
    "ray": f'{TORCH_CPU} && pip install -e ".[ray]"',
    "peers": f'{TORCH_CPU} && pip install -e ".[peers]"',
    "benchmarl": f'{TORCH_CPU} && pip install -e ".[benchmarl]"',
}
"""Optional extra -> the command that installs it, run in a clone of the repository."""


def missing_dependency(what: str, extra: str) -> DependencyNotInstalled:
    """The :class:`DependencyNotInstalled` to raise: ``"<what>: <install command of extra>
    (in a clone of ccbf-env)"``.

    ``what`` says what needs which package, e.g. ``"rendering needs pygame"``; ``extra`` is a
    key of :data:`INSTALL_COMMANDS`.
    """
    return DependencyNotInstalled(f"{what}: {INSTALL_COMMANDS[extra]} (in a clone of ccbf-env)")
