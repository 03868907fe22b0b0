"""Shared test helpers: small analytic cases and meshes, service settings, cases and submissions in a
test database, and scoring what is queued. Test modules and conftest files import these from here,
never from another test module or a conftest."""
from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from solver.bundle import CaseBundle
from solver.grid import Grid

if TYPE_CHECKING:  # the solver tests import this module without loading the service
    from service.config import Settings


def affine_case(case_id="affine-1", A=None, t=None) -> CaseBundle:
    """A 24x20x16 case (2, 2, 2.5 mm) whose truth is u = A x + t with its exact affine inverse, a prostate box."""
    from solver.fields import sample_labels_displaced

    grid = Grid(size=(24, 20, 16), spacing=(2.0, 2.0, 2.5), origin=(-20.0, -15.0, 0.0))
    A = np.diag([0.02, -0.015, 0.01]) if A is None else A
    t = np.array([1.0, -0.5, 0.8]) if t is None else t
    x = grid.voxel_centers()
    u = x @ A.T + t
    M = np.linalg.inv(np.eye(3) + A)
    w = x @ (M - np.eye(3)).T - M @ t
    labels = np.ones(grid.shape, np.uint8)
    labels[5:11, 6:14, 8:16] = 3
    deformed_labels = sample_labels_displaced(labels, grid, w)  # L'(y) = L(y + w(y))
    valid = np.zeros(grid.shape, bool)
    valid[3:-3, 3:-3, 3:-3] = True
    return CaseBundle(case_id=case_id, suite="test", grid=grid, labels_table={0: "outside", 1: "soft_tissue", 3: "prostate"},
                      reference_image=np.random.default_rng(0).normal(size=grid.shape).astype(np.float32),
                      reference_labels=labels, deformed_image=np.zeros(grid.shape, np.float32),
                      deformed_labels=deformed_labels, forward=u.astype(np.float32), inverse=w.astype(np.float32),
                      valid=valid, scene={"name": "affine"}, stats={"dof": 3}, solver_version="test",
                      mesh_nodes=np.vstack([np.zeros(3), np.eye(3)]), mesh_tets=np.array([[0, 1, 2, 3]]), mesh_material=np.array([1]),
                      mesh_displacement=np.zeros((4, 3)), mesh_constrained=np.array([0]), mesh_loaded=np.array([], int),
                      material_table={"1": {"name": "soft_tissue", "E_kPa": 1.0, "nu": 0.35}})


def smooth_affine_case(case_id) -> CaseBundle:
    """The analytic affine case with a smooth reference image and its deformed image warped through
    the exact inverse, so that a registration has something to find."""
    from scipy import ndimage

    from solver.imaging import warp_image
    case = affine_case(case_id)
    img = ndimage.gaussian_filter(np.random.default_rng(1).normal(size=case.grid.shape), 2.0) * 400.0
    case.reference_image = img.astype(np.float32)
    case.deformed_image = warp_image(img, case.inverse, case.grid)
    return case


def jittered_box(n=5, size=10.0, jitter=0.2, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """A tet mesh of the cube [0, size]^3 mm, n nodes a side, interior nodes jittered; (nodes (N, 3), tets (M, 4))."""
    from skfem import MeshTet

    from solver import fem

    m = MeshTet.init_tensor(*[np.linspace(0.0, size, n)] * 3)
    p = m.p.T.copy()
    t = fem.orient_tets(p, m.t.T.copy())  # orient before jittering, so an inversion would show
    h = size / (n - 1)
    interior = np.all((p > 1e-9) & (p < size - 1e-9), axis=1)
    rng = np.random.default_rng(seed)
    p[interior] += rng.uniform(-jitter * h, jitter * h, (interior.sum(), 3))
    assert fem.mesh_quality(p, t)["n_inverted"] == 0
    return p, t


def score_all(api) -> list[int]:
    """Score every queued submission of the test service ``api`` in this process; their ids."""
    from sqlalchemy import select

    from service.models import Submission
    from service.scoring import TruthCache, process_submission

    with api.factory() as s:
        ids = list(s.scalars(select(Submission.id).where(Submission.status == "queued")))
    for sid in ids:
        process_submission(sid, api.factory, api.settings, cache=TruthCache(2))
    return ids


REPO = Path(__file__).resolve().parents[1]
REDIS_URL = "redis://127.0.0.1:6379/0"  # the real Redis of the Celery tests
LEASE_S = 3.0  # their scoring lease, s


# -- the service's test database -----------------------------------------------------

PG_USERS = ("postgres", "root")
PG_HOST = "127.0.0.1:5432"


def pg_admin_url() -> str | None:
    """``postgresql://USER@HOST`` of the first PG_USERS that can connect to the local server, or None."""
    import psycopg

    for user in PG_USERS:
        try:
            with psycopg.connect(f"postgresql://{user}@{PG_HOST}/test", connect_timeout=3):
                return f"postgresql://{user}@{PG_HOST}"
        except Exception:  # noqa: BLE001 - try the next user
            continue
    return None


def pg_exec(admin: str, sql: str) -> None:
    """Run ``sql`` with autocommit on the ``test`` database of the admin URL (CREATE/DROP DATABASE)."""
    import psycopg

    with psycopg.connect(f"{admin}/test", autocommit=True) as c:
        c.execute(sql)


def make_settings(data_dir: Path, url: str, **kw) -> Settings:
    """Explicit values, so PHYSREG_* variables set by the environment or another fixture do not leak in."""
    from service.config import Settings

    for k, v in dict(embedded_worker=False, broker_url="", lease_s=600.0, max_attempts=3, max_upload_mb=None,
                     submissions_per_day=50, team_submissions_per_day=200, admin_token=None, cors_origins=[]).items():
        kw.setdefault(k, v)
    return Settings(data_dir=data_dir, database_url=url, **kw)


def write_case(data_dir: Path, case_id: str = "affine-1", suite: str = "test", *, split: str = "test",
               visibility: str = "public", kind: str = "surface", scale: float = 1.0, A=None, t=None) -> Path:
    """Write ``affine_case`` as a bundle under ``data_dir/cases/<suite>/`` with the given scene fields; its path."""
    from solver.bundle import write_bundle

    case = affine_case(case_id, A=A, t=t)
    case.suite = suite
    case.scene = {"suite": suite, "case_id": case_id, "split": split, "visibility": visibility,
                  "load": {"kind": kind, "scale": scale}}
    return write_bundle(data_dir / "cases" / suite / f"{case_id}.h5", case)


def register(factory, path: Path):
    """Register the bundle at ``path`` in the database; the case row."""
    from service import crud

    with factory() as s:
        case = crud.register_bundle(s, path)
        s.commit()
        return case


def truth_inverse(path: Path) -> np.ndarray:
    """The bundle's exact inverse field (Z, Y, X, 3) mm."""
    from solver.bundle import BundleReader

    with BundleReader(path) as b:
        return b.array("truth/inverse")


def wait_for(predicate, timeout: float = 20.0, interval: float = 0.05):
    """The first truthy value of ``predicate()``, polled every ``interval`` s; AssertionError after ``timeout`` s."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"condition not met within {timeout} s")


def add_submission(factory, settings: Settings, case_id: str, field: np.ndarray, *, team: str = "lab",
                   method: str = "m", convention: str = "inverse", status: str = "queued", **kw) -> int:
    """A submission row with its stored file, as the upload route leaves it (no HTTP involved)."""
    import hashlib

    from service import crud
    from service.models import Submission, Team
    from sqlalchemy import select

    rel = Path("uploads") / f"{uuid.uuid4().hex}.npy"
    (settings.data_dir / rel).parent.mkdir(parents=True, exist_ok=True)
    np.save(settings.data_dir / rel, field)
    with factory() as s:
        t = s.scalar(select(Team).where(Team.name == team)) or crud.create_team(s, team)[0]
        m = crud.get_or_create_method(s, t, method)
        case = crud.get_case(s, case_id)
        sub = Submission(method_id=m.id, case_id=case.id, file_path=str(rel), filename="field.npy",
                         size_bytes=(settings.data_dir / rel).stat().st_size,
                         sha256=hashlib.sha256((settings.data_dir / rel).read_bytes()).hexdigest(),
                         format="npy", convention=convention, status=status, **kw)
        s.add(sub)
        s.commit()
        return sub.id


@dataclass
class Api:
    """A TestClient on the real app plus a team token."""
    client: object
    token: str
    settings: Settings
    factory: object

    @property
    def auth(self) -> dict:
        """The team's Authorization header."""
        return {"Authorization": f"Bearer {self.token}"}

    def upload(self, case_id: str, field: np.ndarray | bytes, filename: str = "field.npy", token: str | None = None,
               **form):
        """POST a field (array, sent as .npy, or file bytes) to the case; extra form fields in ``form``."""
        import io

        if isinstance(field, np.ndarray):
            buf = io.BytesIO()
            np.save(buf, field)
            field = buf.getvalue()
        form.setdefault("method", "m")
        headers = {"Authorization": f"Bearer {token or self.token}"}
        return self.client.post(f"/api/v1/cases/{case_id}/submissions", headers=headers,
                                files={"field": (filename, field, "application/octet-stream")},
                                data={k: str(v) for k, v in form.items()})


def new_team(factory, name: str = "lab") -> str:
    """Create team ``name``; its API token."""
    from service import crud

    with factory() as s:
        _, token = crud.create_team(s, name)
        s.commit()
    return token


def uploads_on_disk(settings: Settings) -> list[Path]:
    """Every stored upload file under the uploads dir, sorted."""
    root = settings.uploads_dir
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


def get_paths(routes, prefix: str = "") -> list[str]:
    """Every GET path of the app, walking included routers (FastAPI >= 0.16x wraps them)."""
    from starlette.routing import Route

    out = []
    for route in routes:
        if isinstance(route, Route):
            if "GET" in (route.methods or ()):
                out.append(prefix + route.path)
        elif hasattr(route, "original_router"):
            out += get_paths(route.original_router.routes, prefix + route.include_context.prefix)
        elif hasattr(route, "routes"):
            out += get_paths(route.routes, prefix + getattr(route, "path", ""))
    return out


# -- streamed multipart bodies (the upload parser's tests) ------------------------------

BOUNDARY = "----physregtest"
CHUNK = 1 << 20
MULTIPART_CT = f"multipart/form-data; boundary={BOUNDARY}"


def multipart_body(n_chunks: int, filename: str = "f.npy", rss: list | None = None):
    """A streamed multipart upload of ``n_chunks`` MiB (async generator) and its field's sha256 (None past 8 MiB);
    ``rss`` collects this process's RSS after each chunk."""
    import psutil

    proc = psutil.Process()
    head = (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"method\"\r\n\r\nm\r\n"
            f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"field\"; filename=\"{filename}\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode()
    tail = f"\r\n--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"units\"\r\n\r\nmm\r\n--{BOUNDARY}--\r\n".encode()
    block = bytes(range(256)) * (CHUNK // 256)

    async def gen():
        yield head
        for _ in range(n_chunks):
            yield block
            if rss is not None:
                rss.append(proc.memory_info().rss)
        yield tail

    return gen(), hashlib.sha256(block * n_chunks).hexdigest() if n_chunks <= 8 else None


@contextmanager
def celery_worker(redis_env, data_dir: Path, db_url: str, log_path: Path):
    """``physreg worker`` on the ``redis_env`` broker in its own session for the block; SIGTERM, then SIGKILL."""
    env = {**os.environ, **redis_env["env"], "PHYSREG_DATA_DIR": str(data_dir), "PHYSREG_DATABASE_URL": db_url}
    with open(log_path, "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "physreg", "worker"], cwd=REPO, env=env,
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def run_physreg(env: dict, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """``python -m physreg ARGS`` from the repo root with ``env``; its completed process (text output)."""
    return subprocess.run([sys.executable, "-m", "physreg", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300, check=check)


def redis_client(url: str = REDIS_URL):
    """A client of the real Redis at ``url``: skips the test without it, fails it under CI."""
    import pytest
    import redis

    client = redis.Redis.from_url(url, socket_connect_timeout=2)
    try:
        client.ping()
    except Exception as exc:  # noqa: BLE001
        if os.environ.get("CI"):
            pytest.fail(f"Redis not reachable at {url}: {exc}")
        pytest.skip(f"Redis not reachable at {url}: {exc}")
    return client


def box_surface(p, t) -> np.ndarray:
    """The boundary triangles (F, 3) of a tet mesh of a box, normals into the box (as if it were the
    fluid's cavity, the orientation of solver.fem.pressure_load): a closed surface."""
    faces = np.sort(np.concatenate([t[:, [1, 2, 3]], t[:, [0, 2, 3]], t[:, [0, 1, 3]], t[:, [0, 1, 2]]]), axis=1)
    uniq, counts = np.unique(faces, axis=0, return_counts=True)
    bf = uniq[counts == 1]
    q = p[bf]
    n = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    outward = np.einsum("fa,fa->f", n, q.mean(axis=1) - p.mean(axis=0)) > 0
    bf[outward] = bf[outward][:, [0, 2, 1]]
    return bf
