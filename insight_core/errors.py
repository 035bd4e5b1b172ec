"""Domain errors raised by the core; transports map them to status codes in one place."""

from __future__ import annotations


class InsightError(ValueError):
    """Bad input: names the field, what was expected and what arrived."""

    def __init__(self, field: str, expected: str, got: object):
        self.field = field
        self.expected = expected
        self.got = got
        super().__init__(f"{field}: expected {expected}, got {got}")


class ContractMismatch(InsightError):
    """Two feature contracts (payload, dataset, model) disagree on a field."""


class CheckpointError(InsightError):
    """A checkpoint file is missing, malformed or inconsistent."""
