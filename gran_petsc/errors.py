"""User-facing errors: printed as one line, never as a traceback."""


class UserError(Exception):
    """A mistake in the input (scene, bed file, command line) or the environment.

    The message names the offending key/line and what is allowed.
    """


class SolverFailure(Exception):
    """A load step could not be converged, even after step cutting."""
