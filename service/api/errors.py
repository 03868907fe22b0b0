"""HTTP statuses of error codes: the one place an ingest/upload error code becomes a status."""
from __future__ import annotations

from ..ingest import IngestError

# Codes not listed are 422 (the request was understood; its content is not acceptable).
INGEST_STATUS = {
    "bad_multipart": 400, "bad_content_type": 400,
    "too_large": 413, "field_too_large": 413, "too_many_parts": 413,
    "unknown_format": 415, "not_multipart": 415,
    "header_too_large": 431, "team_exists": 409, "hidden_resubmission": 409,
    "storage_unavailable": 503, "storage_full": 507,
}


def http_status(exc: IngestError) -> int:
    """The HTTP status of an ingest/upload error, by its code."""
    return INGEST_STATUS.get(exc.code, 422)


def error_body(code: str, message: str, hint: str = "") -> dict:
    """The JSON error shape of every API error."""
    return {"error": {"code": code, "message": message, "hint": hint}}
