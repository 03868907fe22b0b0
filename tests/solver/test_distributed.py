"""``build-suite --distributed`` on the real Redis with real ``physreg build-worker`` processes.

A tiny suite (one anatomy per split, no ladder, one 4 mm mesh level: 4 cases) is built by two
workers; one is SIGKILLed while it holds a bundle's temporary file open (mid-write). The case is
built again by the other worker, the half-written file is never registered (not a ``*.h5``, not in
the manifest), each suite's manifest lists exactly the bundles present, and a public case equals
the one the local build makes. Redis db 8, a queue and key prefix of its own.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from tests.factories import redis_client

from solver import suites
from solver.bundle import BundleReader
from solver.scene import GridSpec, MeshSettings

REDIS_URL = "redis://127.0.0.1:6379/8"
REPO = Path(__file__).resolve().parents[2]
TINY = suites.SuiteSpec(grid=GridSpec(size=(40, 30, 36), spacing=(4.0, 4.0, 4.0)),
                        mesh=MeshSettings(coarse_voxels=4, levels=[1.0], select_level=False),
                        n_train=1, n_test=1, ladder=())
VT_S = 30.0  # visibility timeout: the killed worker's unacked case goes to the other one after this


@pytest.fixture()
def broker(monkeypatch):
    client = redis_client(REDIS_URL)
    tag = f"physreg-build-test-{uuid.uuid4().hex[:10]}"
    env = {"PHYSREG_BROKER_URL": REDIS_URL, "PHYSREG_BUILD_QUEUE": tag, "PHYSREG_CELERY_KEY_PREFIX": tag + ":",
           "PHYSREG_BUILD_VISIBILITY_TIMEOUT_S": str(VT_S), "PHYSREG_CELERY_RESTORE_INTERVAL_S": "1"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setitem(suites.SUITES, "tiny", TINY)
    monkeypatch.delenv(suites.SECRET_ENV, raising=False)
    try:
        yield {"env": env, "redis": client, "tag": tag}
    finally:
        for key in client.scan_iter(match=f"*{tag}*"):
            client.delete(key)
        client.close()


def start_worker(env: dict, log_path: Path) -> subprocess.Popen:
    with open(log_path, "ab") as log:
        return subprocess.Popen([sys.executable, "-m", "physreg", "build-worker"], cwd=REPO,
                                env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)


def holds_temp_bundle(pid: int) -> bool:
    """True while process ``pid`` has a write_bundle temporary file (``*.h5.tmp``) open."""
    try:
        return any(os.readlink(f"/proc/{pid}/fd/{fd}").endswith(".h5.tmp") for fd in os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return False


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_killed_worker_case_is_rebuilt_and_registered_once(broker, tmp_path):
    from solver.build_coordinator import build_suite_distributed

    out = tmp_path / "cases"
    env = {**broker["env"], "PHYSREG_DATA_DIR": str(tmp_path)}
    logs = [tmp_path / "worker-a.log", tmp_path / "worker-b.log"]
    workers = [start_worker(env, p) for p in logs]
    result: dict = {}
    coord = threading.Thread(target=lambda: result.update(build_suite_distributed("tiny", out, progress=False)))
    try:
        coord.start()
        victim, t_end = None, time.monotonic() + 900
        while victim is None and coord.is_alive() and time.monotonic() < t_end:
            victim = next((w for w in workers if holds_temp_bundle(w.pid)), None)
            time.sleep(0.002)
        assert victim is not None, "no worker was ever seen writing a bundle"
        os.kill(victim.pid, signal.SIGKILL)  # mid-write: its temporary file stays behind, half written
        victim.wait()
        half_written = sorted(p.name for p in out.rglob("*.h5.tmp"))
        coord.join(900)
        assert not coord.is_alive(), "the distributed build did not finish"
    finally:
        for w in workers:
            stop(w)
    assert half_written, "the killed writer left no temporary file"
    assert not result["failed"] and len(result["built"]) == result["n_cases"] == 4, result

    # every case is present once, readable, and is what each suite's manifest lists; nothing staged is left
    for suite in ("tiny", "tiny-test"):
        manifest = json.loads((out / suite / "manifest.json").read_text())
        on_disk = sorted(p.name for p in (out / suite).glob("*.h5"))
        assert [c["file"] for c in manifest["cases"]] == on_disk and len(on_disk) == 2
        for c in manifest["cases"]:
            with BundleReader(out / suite / c["file"]) as b:
                assert b.case_id == c["case_id"] and b.suite == suite
    assert not list(out.rglob("*.staged")) and not list(out.rglob(".build-secret"))
    assert not any(name.endswith(".h5") for name in half_written)  # the service registers *.h5 only

    # the killed worker's case was started by it and built again by the other worker
    texts = [p.read_text(errors="replace") for p in logs]
    killed = texts[workers.index(victim)]
    other = texts[1 - workers.index(victim)]
    started = [line.split("building case ")[1].split()[0] for line in killed.splitlines() if "building case " in line]
    assert started, killed[-2000:]
    assert f"built case {started[-1]} " not in killed and f"built case {started[-1]} " in other
    survivor = next(w for w in workers if w is not victim)
    assert next(b["worker"] for b in result["built"] if b["case_id"] == started[-1]).endswith(f":{survivor.pid}")

    # each case records the cases before it in suite order as compared with, as the local build does
    order = [sc.case_id for sc in suites.split_scenes("tiny", "train")] + ["tiny-test-c00-exp1", "tiny-test-c00-exp2"]
    for k, cid in enumerate(order):
        with BundleReader(out / cid.rsplit("-c00", 1)[0] / f"{cid}.h5") as b:
            assert b.stats["independence"]["compared_with"] == k, cid

    # the hidden split's secret is in its bundles only: not in the broker's keys and values, nor a worker's log
    with BundleReader(out / "tiny-test" / "tiny-test-c00-exp1.h5") as b:
        secret = b.load().suite_secret
    assert secret and all(secret not in t for t in texts)
    for key in broker["redis"].scan_iter(match=f"*{broker['tag']}*"):
        kind = broker["redis"].type(key)
        if kind == b"string":
            assert secret.encode() not in broker["redis"].get(key)

    # the cases are the local build's: the first public case, built here in this process, is the same field
    local = suites.build_one(suites.split_scenes("tiny", "train")[0], tmp_path / "local", None, {})
    with BundleReader(local) as a, BundleReader(out / "tiny" / "tiny-c00-exp1.h5") as b:
        assert np.array_equal(a.array("truth/forward"), b.array("truth/forward"))
        assert a.stats["independence"]["compared_with"] == b.stats["independence"]["compared_with"] == 0


def test_worker_refuses_another_definition_of_the_suite(monkeypatch):
    """A task whose suite spec differs from the worker's own definition (another code version) is refused."""
    from solver import distributed

    monkeypatch.setitem(suites.SUITES, "tiny", TINY)
    spec = distributed.spec_to_json(TINY)
    distributed.register_spec("tiny", spec)  # the same definition: accepted
    with pytest.raises(ValueError, match="differs"):
        distributed.register_spec("tiny", {**spec, "n_train": 2})
    monkeypatch.delitem(suites.SUITES, "tiny")
    distributed.register_spec("tiny", spec)  # unknown here: taken from the task
    assert distributed.spec_to_json(suites.SUITES["tiny"]) == spec


def test_distributed_without_a_broker_is_refused_and_builds_nothing(tmp_path):
    """``--distributed`` with no ``PHYSREG_BROKER_URL``: exit 2, a message naming the variable, no file written."""
    env = {**os.environ, "PHYSREG_BROKER_URL": "", "PHYSREG_DATA_DIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "physreg", "build-suite", "pelvis-quick", "--distributed"], cwd=REPO,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "PHYSREG_BROKER_URL" in r.stderr
    assert not any(tmp_path.rglob("*"))


def test_jobs_with_distributed_is_refused(tmp_path):
    """``--jobs`` starts local worker processes: with ``--distributed`` it is exit 2 with a message, nothing written."""
    env = {**os.environ, "PHYSREG_DATA_DIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "physreg", "build-suite", "pelvis-quick", "--distributed", "--jobs", "2"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--jobs" in r.stderr and "build-worker" in r.stderr
    assert not any(tmp_path.rglob("*"))


def test_local_jobs_build_the_one_process_bundles(tmp_path, monkeypatch, capfd, caplog):
    """``build-suite --jobs 2``: the coordinator with two spawned local processes builds every case of both
    splits, bit for bit the bundles of the one-process build with the same secret, each recording the cases
    before it as compared with; the manifests list them and no staged file or secret file is left.
    ``--public-only`` builds the public split alone, the same bundles again. The processes log as the
    coordinator does, at its level, their pid in each line."""
    import logging

    from solver.build_coordinator import LocalPool, build_suite_distributed

    caplog.set_level(logging.INFO)

    monkeypatch.setitem(suites.SUITES, "tiny", TINY)
    monkeypatch.setenv(suites.SECRET_ENV, "a-secret-for-this-test-only")
    res = build_suite_distributed("tiny", tmp_path / "jobs", progress=False, app=LocalPool(2))
    assert not res["failed"] and len(res["built"]) == res["n_cases"] == 4, res
    assert res["distributed"] is False and res["queue"] == "local (2 processes)"
    pids = {int(b["worker"].rsplit(":", 1)[1]) for b in res["built"]}
    assert len(pids) == 2 and os.getpid() not in pids
    err = capfd.readouterr().err
    for b in res["built"]:
        assert f"solver.distributed[{b['worker'].rsplit(':', 1)[1]}]: building case {b['case_id']} " in err, err[-3000:]
    seq = suites.build_suite("tiny", tmp_path / "one", progress=False)
    assert not seq["failed"] and len(seq["built"]) == 4
    pub = build_suite_distributed("tiny", tmp_path / "pub", progress=False, public_only=True, app=LocalPool(2))
    assert [b["case_id"] for b in pub["built"]] == ["tiny-c00-exp1", "tiny-c00-exp2"] and pub["manifests"].keys() == {"tiny"}
    order = [b["case_id"] for b in seq["built"]]
    for k, cid in enumerate(order):
        suite = cid.rsplit("-c00", 1)[0]
        dirs = ["jobs", "one"] + (["pub"] if suite == "tiny" else [])
        readers = [BundleReader(tmp_path / d / suite / f"{cid}.h5") for d in dirs]
        try:
            for b in readers[1:]:
                for key in ("truth/forward", "truth/inverse", "deformed/image"):
                    assert np.array_equal(readers[0].array(key), b.array(key)), (cid, key)
            assert readers[0].stats["independence"]["compared_with"] == k
            assert readers[1].stats["independence"]["compared_with"] == k
        finally:
            for b in readers:
                b.close()
    manifest = json.loads((tmp_path / "jobs" / "tiny-test" / "manifest.json").read_text())
    assert [c["case_id"] for c in manifest["cases"]] == ["tiny-test-c00-exp1", "tiny-test-c00-exp2"]
    assert not list(tmp_path.rglob("*.staged")) and not list(tmp_path.rglob(".build-secret"))


def test_unknown_case_of_a_subset_is_refused(broker, tmp_path):
    from solver.build_coordinator import build_suite_distributed

    with pytest.raises(KeyError, match="tiny-c07-exp1"):
        build_suite_distributed("tiny", tmp_path, only=["tiny-c00-exp1", "tiny-c07-exp1"], progress=False)
    assert not list(tmp_path.rglob("*.h5*")) and not list(tmp_path.rglob(".build-secret"))


def test_each_build_publishes_with_the_environment_of_its_start(broker, monkeypatch):
    """Two coordinator runs in one process with different key prefixes: the second run's task lands under
    its own prefix (an app reconfigured in place would reuse the first run's connection and prefix)."""
    from solver import distributed

    r, seen = broker["redis"], []
    for k in range(2):
        prefix = f"{broker['tag']}-run{k}:"
        monkeypatch.setenv("PHYSREG_CELERY_KEY_PREFIX", prefix)
        app = distributed.client_app()
        try:
            app.send_task(distributed.TASK_NAME, args=[{}], queue=distributed.queue_name())
        finally:
            app.close()
        seen.append(sorted(key.decode() for key in r.scan_iter(match=f"{prefix}*")))
    assert all(any(key.endswith(distributed.queue_name()) for key in keys) for keys in seen), seen


def test_local_pool_starts_a_rebuild_before_the_cases_waiting():
    """``--jobs``: a case built again for independence (its job has ``compare_with``) is handed to the next
    free process before the cases queued earlier, which then start in the order sent; every result comes
    back (here the jobs are malformed, so each is the exception its process raised)."""
    from solver.build_coordinator import LocalPool

    pool = LocalPool(1)
    try:
        with pool._cv:  # queue all four before the dispatcher hands out the first
            first = [pool.send_task("t", args=[{"case_id": c}]) for c in ("a", "b", "c")]
            again = pool.send_task("t", args=[{"case_id": "r", "compare_with": []}])
        outs = [res.get(propagate=False) for res in first + [again]]
    finally:
        pool.close()
    assert pool.started == ["r", "a", "b", "c"]
    assert all(isinstance(o, KeyError) for o in outs), outs


def test_a_rebuild_is_told_the_draws_its_first_attempt_could_not_solve(tmp_path):
    """The coordinator reads a staged bundle's ``stats.independence.unsolvable_draws`` and
    ``out_of_range_draws`` (the root ``stats`` attribute, as written by solver.bundle) into the rebuild's
    job, through JSON as a broker carries it; none recorded reads as empty lists."""
    import h5py

    from solver.build_coordinator import _job, _known_draws

    staged = tmp_path / "case.h5.staged"
    entries = ["draw 0: Newton did not converge: reached load 0.97 of 1", "draw 2: the prescribed ..."]
    far = [[1, 3.51], [3, 12.4]]
    with h5py.File(staged, "w") as f:
        f.attrs["stats"] = json.dumps({"independence": {"unsolvable_draws": entries, "redraws": 3,
                                                        "out_of_range_draws": far}})
    known = _known_draws(staged)
    assert known == {"known_unsolvable": entries, "known_out_of_range": far}
    with h5py.File(staged, "w") as f:
        f.attrs["stats"] = json.dumps({"dof": 3})
    assert _known_draws(staged) == {"known_unsolvable": [], "known_out_of_range": []}
    sc = suites.split_scenes("pelvis-quick", "train")[0]
    job = json.loads(json.dumps(_job("pelvis-quick", {}, sc, None, compare_with=[], known=known)))
    assert job["known_unsolvable"] == entries and job["known_out_of_range"] == far and job["compare_with"] == []
    # the draw it shipped, found correlated by the coordinator, travels too
    with h5py.File(staged, "w") as f:
        f.attrs["stats"] = json.dumps({"prostate_mean_displacement_mm": 6.25,
                                       "independence": {"unsolvable_draws": entries, "shipped_draw": 1}})
    known = _known_draws(staged, np.float64(0.93124), "pelvis-quick-c01-exp1")
    job = json.loads(json.dumps(_job("pelvis-quick", {}, sc, None, compare_with=[], known=known)))
    assert job["known_correlated"] == [[1, 0.9312, "pelvis-quick-c01-exp1", 6.25]]
