"""The project's own exceptions.

Every failure a user can cause by giving us a file or a motion is one of these two classes, so the command
line can map them to exit statuses (2 and 3) and print the message without a traceback.
"""


class GyrocalError(Exception):
    """Base class of the errors gyrocal raises on purpose."""


class InputError(GyrocalError, ValueError):
    """The input is unusable: missing column, NaN, bad time stamps, wrong units ... (exit status 2).

    The message names the row or column and the problem.
    """


class UnobservableError(GyrocalError):
    """The motion does not determine the calibration (exit status 3).

    ``parameters`` lists the parameter names that the data leave undetermined; ``reasons`` says why
    (for example which rotations are full turns or turns about the reference vector).
    """

    def __init__(self, message, parameters=(), reasons=()):
        super().__init__(message)
        self.parameters = list(parameters)
        self.reasons = list(reasons)
