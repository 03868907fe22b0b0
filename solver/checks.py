"""The result of one verification check (``physreg verify``), shared by the modules that run checks."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Check:
    """One check: its name, whether it passed, and the figures it measured (JSON-ready)."""
    name: str
    passed: bool
    figures: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The check as a JSON-ready dict: name, passed, figures."""
        return {"name": self.name, "passed": bool(self.passed), "figures": self.figures}
