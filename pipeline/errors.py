"""The one error type of bad user input."""
from __future__ import annotations


class InputError(Exception):
    """Bad user input: the CLI prints the one-line message and exits with code 2.

    ``path`` names the file, folder or setting at fault; ``problem`` says what is wrong in a
    few words. Only this is printed, so both must make sense to someone who did not read the
    code.
    """

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
