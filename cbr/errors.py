"""The library's exceptions.  Each carries the data needed to debug it."""

from __future__ import annotations

__all__ = ["CbrError", "ParameterError", "ConvergenceError", "FoldError"]


class CbrError(Exception):
    """Base class of every error raised by :mod:`cbr`."""


class ParameterError(CbrError, ValueError):
    """A parameter is outside its physical range.

    Attributes: ``name`` (the parameter, with its unit), ``value``, ``allowed``
    (a human-readable range or rule).
    """

    def __init__(self, name: str, value: object, allowed: str):
        self.name, self.value, self.allowed = name, value, allowed
        super().__init__(f"{name} = {value!r} is not allowed; expected {allowed}")


class ConvergenceError(CbrError, RuntimeError):
    """A solve did not converge; no (possibly wrong) answer is returned.

    Attributes: ``residual`` (max-norm of the scaled constraint residual at the
    last iterate), ``iterations``, ``alpha_rad`` (the bending angle solved for).
    """

    def __init__(self, message: str, residual: float, iterations: int, alpha_rad: float | None = None):
        self.residual, self.iterations, self.alpha_rad = residual, iterations, alpha_rad
        extra = f" (residual {residual:.3e} after {iterations} iterations"
        extra += f", alpha = {alpha_rad:.6f} rad)" if alpha_rad is not None else ")"
        super().__init__(message + extra)


class FoldError(ConvergenceError):
    """The equilibrium branch connected to the straight configuration ends (a fold).

    ``alpha_fold_rad`` is the largest bending angle at which the branch was
    still followed; ``alpha_requested_rad`` the angle asked for.
    """

    def __init__(self, alpha_fold_rad: float, alpha_requested_rad: float, residual: float, iterations: int):
        self.alpha_fold_rad = alpha_fold_rad
        self.alpha_requested_rad = alpha_requested_rad
        ConvergenceError.__init__(
            self,
            f"no equilibrium on the branch connected to the straight configuration at "
            f"alpha = {alpha_requested_rad:.6f} rad; the branch folds at about "
            f"alpha = {alpha_fold_rad:.6f} rad ({alpha_fold_rad * 57.29577951308232:.3f} deg)",
            residual,
            iterations,
            alpha_requested_rad,
        )
