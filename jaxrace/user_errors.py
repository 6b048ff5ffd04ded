"""The error types that are the user's doing (a bad track, file, config, output folder,
checkpoint or scenario): every front end reports them as one line, without a traceback.

``jaxrace.cli.main`` prints them as ``jaxrace: error: ...`` and exits with code 2; the app
(``jaxrace.app``) answers them with a 400 and shows the message in the page. Append further
error types to ``USER_ERRORS`` (it is the list ``jaxrace.cli.USER_ERRORS`` names).
"""
from __future__ import annotations

from jaxrace.checkpoint import CheckpointError
from jaxrace.config import ConfigError
from jaxrace.io import FileFormatError
from jaxrace.outputs import OutputError
from jaxrace.track import TrackError

USER_ERRORS: list[type[BaseException]] = [TrackError, FileFormatError, ConfigError, OutputError,
                                          CheckpointError]
try:  # scenario files are user input too
    from jaxrace.scenarios import ScenarioError
    USER_ERRORS.append(ScenarioError)
except ImportError:  # pragma: no cover
    pass
