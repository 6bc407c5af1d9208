"""Exit codes and the errors that map to them."""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILURE = 1  # anything unexpected, or a build limit reached
EXIT_INPUT = 2  # invalid input: a scenario file, an option, a path
EXIT_CHECK = 3  # a check failed (verify, expectations)


class InputError(ValueError):
    """Invalid input from the user; ``problems`` holds one line per problem."""

    def __init__(self, problems):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class CheckFailed(RuntimeError):
    """A verification or expectation did not hold (exit code 3)."""


class Stopped(RuntimeError):
    """Work stopped cleanly at a limit the user set (a build's time or region limit): exit 1,
    its message alone (it already says what stopped and why)."""


class Diverged(Stopped):
    """A closed-loop run stopped because its state stopped being finite (exit 1, its message
    alone: which controller, when, and what to change)."""
