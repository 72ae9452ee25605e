"""Errors that mean "the input is wrong, here is what to do", shown by the CLI without a traceback."""


class UserError(Exception):
    """Base class: the message says what went wrong and what to do about it."""


class ConfigError(UserError, ValueError):
    """A configuration value that cannot work."""
