"""The one error type of ingest: a machine-readable code, a message naming the file, a hint.

No HTTP status here: the API layer maps codes to statuses (``service.api.errors``).
"""
from __future__ import annotations


class IngestError(ValueError):
    """A problem with an uploaded file or form: ``code`` (stable, for clients), ``message``, ``hint``."""

    def __init__(self, code: str, message: str, hint: str = ""):
        super().__init__(message)
        self.code, self.message, self.hint = code, message, hint

    def to_dict(self) -> dict:
        """The error as the JSON body's ``{"code", "message", "hint"}``."""
        return {"code": self.code, "message": self.message, "hint": self.hint}


def corrupt(filename: str, what: str, exc: Exception | str = "") -> IngestError:
    """``corrupt_file``: truncated or not a valid ``what`` file."""
    detail = f": {exc}" if str(exc) else ""
    return IngestError("corrupt_file", f"{filename} is truncated or not a valid {what} file{detail}",
                       f"re-save the field as {what} and upload the complete file")


def external_data(filename: str, detail: str, hint: str) -> IngestError:
    """``external_data``: the header points at data outside the uploaded file (never read)."""
    return IngestError("external_data", f"{filename} {detail}; data outside the uploaded file is never read", hint)
