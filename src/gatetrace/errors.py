"""The one exception type that the command line turns into a one-line message."""


class GatetraceError(Exception):
    """A problem with the user's input (config, file, argument, observation).

    The message is one sentence that names what is wrong and, where it helps, what is allowed.
    The CLI prints it without a traceback and exits with status 2.
    """
