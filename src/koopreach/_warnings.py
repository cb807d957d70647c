"""Warnings issued when a Koopman approximation cannot be trusted."""


class AccuracyWarning(UserWarning):
    """A reachable set or fit whose accuracy diagnostics exceed their bounds.

    Issued, never silently swallowed, when the eigenfunction fit residual is
    large, a query leaves the fitted data region, or the inverse of the
    eigenfunction map fails to converge.  The message states the diagnostic.
    """
