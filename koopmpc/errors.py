"""The koopmpc exception and warning family.

Every error koopmpc raises for a bad argument is a :class:`KoopmpcError`, which is a
:class:`ValueError`, so ``except ValueError`` keeps working for callers that do not know
koopmpc. Messages name the argument, what it was and what was expected.

Numerical trouble that does not stop the computation (rank deficiency, unstable modes,
solver fallbacks) is reported with a :class:`NumericalWarning` or in a status field,
never hidden as a silent NaN.
"""

from __future__ import annotations


class KoopmpcError(ValueError):
    """Base class of every error raised by koopmpc for a bad argument or file."""


class ModelFileError(KoopmpcError):
    """A model, dataset or result file is missing, corrupt, altered or of another version.

    The message names the file and, when one is at fault, the field.
    """


class ResourceError(KoopmpcError, MemoryError):
    """A requested size cannot be held in memory (checked before allocating, with the sizes)."""


class MissingExtraError(KoopmpcError, ImportError):
    """A feature needs an optional dependency (an *extra*) that is not installed."""

    def __init__(self, package: str, extra: str, feature: str) -> None:
        super().__init__(
            f"{feature} needs the optional package {package!r}; install it with "
            f"`pip install 'koopmpc[{extra}]'`"
        )
        self.package = package
        self.extra = extra


class NumericalWarning(UserWarning):
    """Numerical trouble that was handled but that the user should know about."""


def require(package: str, extra: str, feature: str):
    """Import an optional dependency or raise :class:`MissingExtraError`.

    Parameters
    ----------
    package : str
        Importable module name, e.g. ``"mujoco"``.
    extra : str
        The koopmpc extra that installs it, e.g. ``"sim"``.
    feature : str
        What the caller is trying to do, for the message.

    Returns
    -------
    module
        The imported module.
    """
    import importlib

    try:
        return importlib.import_module(package)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingExtraError(package, extra, feature) from exc
