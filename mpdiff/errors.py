"""Errors that the command line turns into one clear line and exit status 2."""


class InputError(ValueError):
    """Bad user input: a file, key, shape, value or option. The message starts with the file or option."""
