"""Errors a user can act on. The CLI prints them without a traceback."""


class UserError(Exception):
    """A problem with the user's input or environment (bad path, bad flag, corrupt file).

    The message must say what is wrong and where (file, episode, field) and, where it can,
    what to do about it.
    """
