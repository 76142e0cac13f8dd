"""Typed errors with messages a user can act on.

Library code raises these; only the CLI turns them into ``Error: ...`` and an
exit code.
"""

from __future__ import annotations


class AatrackError(Exception):
    """Base class of every error the project raises on purpose."""


class InputError(AatrackError):
    """Bad input data: names the file, the record and the field."""

    def __init__(self, file, message: str, record: str | int | None = None, field: str | None = None):
        self.file = str(file)
        self.record = record
        self.field = field
        self.reason = message
        parts = [self.file]
        if record is not None:
            parts.append(f"record {record}")
        if field is not None:
            parts.append(f"field '{field}'")
        super().__init__(": ".join(parts) + ": " + message)

    def __reduce__(self):  # rebuilt from its parts (a cluster task's error crosses processes pickled)
        return (type(self), (self.file, self.reason, self.record, self.field))


class SchemaError(AatrackError):
    """An artifact does not match its schema: names the file and the column."""

    def __init__(self, file, message: str, column: str | None = None):
        self.file = str(file)
        self.column = column
        where = f"{self.file}: column '{column}'" if column else self.file
        super().__init__(f"{where}: {message}")
        self.reason = message

    def __reduce__(self):
        return (type(self), (self.file, self.reason, self.column))


class ConfigError(AatrackError):
    """A manifest or stage config is wrong."""


class StageError(AatrackError):
    """A stage could not produce a trustworthy result (numbers and what to try)."""
