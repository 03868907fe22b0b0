"""Processes and HTTP for the reliability benchmark: ``physreg serve`` / ``physreg worker`` in their
own sessions on loopback, SIGKILLs, RSS over time, and waiting for submissions over the API.

The helpers live in :mod:`benchmarks.live` (shared with the other benchmarks and the tests); this
module keeps their old import path for the reliability modules and other importers.
"""
from __future__ import annotations

from .live import (REPO, Proc, RssOverTime, Server, children_matching, cli, free_port, npy_bytes, physreg_cmd,
                   session_members, status, tree_rss_mb, upload, wait_final)

__all__ = ["REPO", "Proc", "RssOverTime", "Server", "children_matching", "cli", "free_port", "npy_bytes",
           "physreg_cmd", "session_members", "status", "tree_rss_mb", "upload", "wait_final"]
