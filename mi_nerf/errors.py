"""The one exception type for user mistakes: the CLI prints its message on one line."""


class UserError(Exception):
    """Bad input or environment that the user can fix; the message says what and how.

    The command-line interface catches this, prints ``error: <message>`` and exits with
    status 2, with no traceback. Anything else escaping is a bug in mi_nerf.
    """
