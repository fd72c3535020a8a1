"""One exception root for the product; each error subclasses the built-in it refines."""

from __future__ import annotations


class LPVDSError(Exception):
    """Root of every error raised on purpose by lpvds."""


class DataError(LPVDSError, ValueError):
    """Demonstration data that cannot be learned from (names the source, demo and field)."""


class SettingsError(LPVDSError, ValueError):
    """A setting (ξ, ε, κ, ρ, ...) outside its range; ``parameter`` names it, ``value`` is what was given,
    ``requirement`` says what it must be (e.g. "the decay rate ξ [1/s] must be a finite number > 0")."""

    def __init__(self, message: str, parameter: str = "", value=None, requirement: str = ""):
        super().__init__(message)
        self.parameter = parameter
        self.value = value
        self.requirement = requirement or message


class LayoutError(LPVDSError, ValueError):
    """A decomposition into subsystems that is malformed for the data's dimension."""


class ModelFileError(LPVDSError, ValueError):
    """A model file that is missing, truncated, of an unknown version, or inconsistent."""


class WireError(LPVDSError, ValueError):
    """A message that does not decode to the wire schema (version, shape, dtype, size)."""


class SolverError(LPVDSError, RuntimeError):
    """A convex solve that did not return an optimal answer (after the retries of lpvds.sdp and the
    learner's fallback to one subsystem); ``exit_code`` 5, the code ``lpvds learn`` exits with.

    Carries what is needed to investigate: the solver ``status`` string and the
    ``problem`` (a cvxpy Problem, or None when the failure came over the wire).
    """

    exit_code = 5

    def __init__(self, message: str, status: str = "", problem=None):
        super().__init__(message)
        self.status = status
        self.problem = problem


class NotCertifiedError(LPVDSError):
    """A model whose certificate does not hold, refused before it moves a robot
    (:func:`lpvds.certificate.require_certified`); ``failures`` lists why; ``exit_code`` 3."""

    exit_code = 3

    def __init__(self, message: str, failures=()):
        super().__init__(message)
        self.failures = tuple(failures)


class NotFittedError(LPVDSError, AttributeError):
    """A learner used before ``fit``."""
