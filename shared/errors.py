"""Named exceptions shared by the core and the command-line shells."""

from __future__ import annotations


class UserError(Exception):
    """Something the user can fix (a bad file, argument or recording): one line, exit code 2."""


class ScenarioError(UserError):
    """A scenario file that cannot be used; the message names the file, the key and the reason."""

    def __init__(self, file: str, key: str, reason: str) -> None:
        self.file, self.key, self.reason = file, key, reason
        super().__init__(f"{file}: {key}: {reason}" if key else f"{file}: {reason}")
