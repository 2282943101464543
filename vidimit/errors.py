"""The one exception type that means "the user gave us something we cannot use".

The CLI turns an `InputError` into a single line on stderr and exit code 2; any other exception
is a bug and keeps its traceback. Raise it at public boundaries with the evidence in the message
(the file, the value, what was expected) and, where there is one, what to do about it.
"""


class InputError(ValueError):
    """Bad input from the user: a file, a flag, an env id, a checkpoint. Exit code 2."""
