"""The one error type of the ScanNet readers, and the helper that words its messages."""

from __future__ import annotations

__all__ = ["ScanNetFormatError", "field_error"]


class ScanNetFormatError(ValueError):
    """A ScanNet file is missing, malformed, truncated or uses an unsupported feature (message names file + field)."""


def field_error(path, field_name: str, value, why: str) -> ScanNetFormatError:
    """The error for one bad field of a file: ``"<path>: field <field_name>=<value!r> <why>"``."""
    return ScanNetFormatError(f"{path}: field {field_name}={value!r} {why}")
