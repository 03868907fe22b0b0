"""Names that end up in tables, CSV files and HTML pages: the one place they are validated.

Method names keep the rule ``POST /methods`` always had (ASCII letters, digits and ``._+-``,
starting with a letter or digit): no formula lead-in (``= + - @``), no control or bidi
characters, no spaces. Team names, chosen by the organisers, may hold any printable Unicode but no
control, format (bidi overrides, zero-width), separator or private-use characters, no leading or
trailing space and no formula lead-in.
"""
from __future__ import annotations

import re
import unicodedata

from .ingest import IngestError

MAX_NAME = 100
METHOD_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._+-]*$"
_METHOD_RE = re.compile(METHOD_PATTERN)
FORMULA_LEAD = ("=", "+", "-", "@", "\t", "\r")
# Cc control (NUL, CR, LF, tab), Cf format (U+202E and the other bidi controls, zero-width), Cs
# surrogates, Co private use, Cn unassigned, Zl/Zp line and paragraph separators.
_REFUSED_CATEGORIES = {"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"}


def method_name_problem(name: str) -> str | None:
    """Why ``name`` is not a valid method name, or None if it is."""
    if not isinstance(name, str) or not name:
        return "a method name is required"
    if len(name) > MAX_NAME:
        return f"method names are at most {MAX_NAME} characters (got {len(name)})"
    if not _METHOD_RE.fullmatch(name):
        return ("method names use ASCII letters, digits and . _ + -, starting with a letter or digit "
                f"(got {_shown(name)})")
    return None


def team_name_problem(name: str) -> str | None:
    """Why ``name`` is not a valid team name, or None if it is."""
    if not isinstance(name, str) or not name:
        return "a team name is required"
    if len(name) > MAX_NAME:
        return f"team names are at most {MAX_NAME} characters (got {len(name)})"
    bad = sorted({f"U+{ord(ch):04X}" for ch in name if unicodedata.category(ch) in _REFUSED_CATEGORIES})
    if bad:
        return "team names may not contain control, format or separator characters (" + ", ".join(bad[:5]) + ")"
    if name != name.strip():
        return "team names may not start or end with spaces"
    if name.startswith(FORMULA_LEAD):
        return "team names may not start with = + - @ (spreadsheet formula lead-in)"
    return None


def check_method_name(name: str) -> str:
    """``name`` if valid, else IngestError 422 ``bad_method_name``."""
    problem = method_name_problem(name)
    if problem:
        raise IngestError("bad_method_name", problem, "e.g. my-demons or ants-syn_1.2")
    return name


def check_team_name(name: str) -> str:
    """``name`` if valid, else IngestError 422 ``bad_team_name``."""
    problem = team_name_problem(name)
    if problem:
        raise IngestError("bad_team_name", problem, "e.g. Lab of Imaging, TU Delft")
    return name


def csv_cell(value) -> object:
    """A CSV cell that no spreadsheet runs as a formula: text starting with = + - @ tab or CR gets a
    leading apostrophe (OWASP's advice). Numbers are left alone, so negative values stay numbers."""
    if isinstance(value, str) and value.startswith(FORMULA_LEAD):
        return "'" + value
    return value


def _shown(name: str) -> str:
    return ascii(name[:40])
