"""The one exception type vkd raises for user mistakes (bad input, missing files, wrong options).

Commands catch :class:`VkdError` and print its message, never a traceback: the message
names the problem and the fix.
"""
from __future__ import annotations


class VkdError(Exception):
    """A user-facing error: ``str(error)`` says what is wrong and how to fix it."""

    def __init__(self, problem: str, fix: str | None = None):
        self.problem = problem
        self.fix = fix
        super().__init__(problem if fix is None else f"{problem}\n  fix: {fix}")
