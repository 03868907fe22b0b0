"""The reliability benchmark's lab: a data dir with one case, its own SQLite database and a team,
and the polling helpers the fault scenarios share (benchmarks/reliability_faults.py, reliability_broker.py)."""
from __future__ import annotations

import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from .client import FINAL, SCORED
from .live import Server, cli, npy_bytes, status, upload

_field_lock = threading.Lock()


@dataclass
class Lab:
    """A data dir with the case bundle, its own SQLite database and a team."""
    root: Path
    bundle: Path
    case_id: str
    inverse: np.ndarray
    env: dict = field(default_factory=dict)
    token: str = ""
    n: int = 0

    @classmethod
    def make(cls, parent: Path, bundle: Path, case_id: str, suite: str, inverse: np.ndarray, **env) -> "Lab":
        """A new lab under ``parent`` with a copy of ``bundle`` in ``suite`` and a team; ``env`` overrides settings."""
        root = parent / f"lab-{uuid.uuid4().hex[:8]}"
        data = root / "data"
        (data / "cases" / suite).mkdir(parents=True)
        shutil.copyfile(bundle, data / "cases" / suite / bundle.name)
        lab = cls(root, bundle, case_id, inverse)
        lab.env = {"PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data / 'physreg.db'}",
                   "PHYSREG_BROKER_URL": "", "PHYSREG_SUBMISSIONS_PER_DAY": "0",
                   "PHYSREG_TEAM_SUBMISSIONS_PER_DAY": "0", "PHYSREG_ACCESS_LOG": "0", **env}
        lab.token = cli(lab.env, "admin", "create-team", "faults").splitlines()[-1]
        return lab

    @property
    def data(self) -> Path:
        """The lab's data dir."""
        return Path(self.env["PHYSREG_DATA_DIR"])

    def field(self) -> bytes:
        """The exact inverse with a distinct tiny offset: never a duplicate of an earlier upload."""
        with _field_lock:
            self.n += 1
            n = self.n
        return npy_bytes(self.inverse + np.float32(1e-5 * n))

    def server(self, name: str, **env) -> Server:
        """A (not yet started) server on this lab, logging to ``<root>/<name>.log``; ``env`` overrides settings."""
        return Server({**self.env, **env}, self.root / f"{name}.log")


def result(name: str, what: str, injected: int, survived: int, accepted: list[int], final: dict, **extra) -> dict:
    """A scenario's row: injected, survived, accepted, lost (accepted but never scored) and ``extra`` figures."""
    lost = [i for i in accepted if final.get(i, {}).get("status") not in SCORED]
    attempts = [final[i].get("attempts", 0) for i in accepted if i in final]
    return {"name": name, "what": what, "injected": injected, "survived": survived, "accepted": len(accepted),
            "lost": len(lost), "lost_ids": lost[:20], "max_attempts_seen": max(attempts, default=0), **extra}


def burst(lab: Lab, url: str, n: int, prefix: str) -> list[int]:
    """Upload ``n`` distinct fields as methods ``prefix-k``; their submission ids."""
    with httpx.Client(timeout=60) as c:
        return [upload(c, url, lab.token, lab.case_id, lab.field(), f"{prefix}-{k}").json()["id"] for k in range(n)]


def wait_scoring(url: str, ids: list[int], timeout_s: float = 10.0) -> int | None:
    """An id seen in 'scoring' (polled every 10 ms), or None."""
    t_end = time.monotonic() + timeout_s
    with httpx.Client(timeout=10) as c:
        while time.monotonic() < t_end:
            for sid in ids:
                st = status(c, url, sid)["status"]
                if st == "scoring":
                    return sid
            if all(status(c, url, sid)["status"] in FINAL for sid in ids):
                return None
            time.sleep(0.01)
    return None


def until(url: str, sid: int, pred, timeout_s: float = 60.0) -> float:
    """Monotonic time at which submission ``sid``'s status first satisfies ``pred`` (polled every 20 ms)."""
    t_end = time.monotonic() + timeout_s
    with httpx.Client(timeout=10) as c:
        while time.monotonic() < t_end:
            if pred(status(c, url, sid)):
                break
            time.sleep(0.02)
    return time.monotonic()


def healthy(url: str, timeout_s: float = 10.0) -> bool:
    """True once /healthz answers 200 within ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return False
