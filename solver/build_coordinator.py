"""The coordinator of ``physreg build-suite NAME --distributed`` (the queue and its workers: solver.distributed).

It publishes one task per case that is not built yet, takes the results in suite order, checks each
staged bundle (it opens, it is the case asked for, its truth field is independent of the earlier
cases: else that case is built again against them), renames the staged bundles into place, and
writes each suite's manifest once every case is there and readable. The summary has the keys of
``suites.build_suite``'s, plus ``manifests``, ``workers`` and ``temp_files``.
"""
from __future__ import annotations

import heapq
import itertools
import json
import logging
import os
import threading
import time
from pathlib import Path

from . import distributed as d

log = logging.getLogger(__name__)


def _job(name: str, spec: dict, sc, out_arg: str | None, compare_with=None, known=None) -> dict:
    return {"name": name, "spec": spec, "split": sc.split, "suite": sc.suite, "case_id": sc.case_id,
            "out": out_arg, "compare_with": compare_with, **(known or {})}


def _known_draws(staged: Path, correlation: float | None = None, with_case: str | None = None) -> dict:
    """What a staged bundle's build found about its draws, whatever it was compared with: the
    ``unsolvable_draws`` and ``out_of_range_draws`` (prostate motion), which a rebuild need not solve again;
    with ``with_case``, also its shipped draw as ``known_correlated`` (it correlates ``correlation`` with
    that earlier case, the reason for the rebuild, so the rebuild need not solve it again either)."""
    import h5py

    with h5py.File(staged, "r") as f:
        stats = json.loads(f.attrs["stats"])
    ind = stats.get("independence", {})
    known = {"known_unsolvable": list(ind.get("unsolvable_draws") or []),
             "known_out_of_range": list(ind.get("out_of_range_draws") or [])}
    if with_case is not None and ind.get("shipped_draw") is not None:
        known["known_correlated"] = [[int(ind["shipped_draw"]), round(float(correlation), 4), with_case,
                                      stats.get("prostate_mean_displacement_mm")]]
    return known


def _send(app, job: dict):
    return app.send_task(d.TASK_NAME, args=[job], queue=d.queue_name())


def _wait(result, poll_s: float = 0.5) -> dict:
    """The task's status dict; an exception the task raised becomes a ``failed`` one."""
    out = result.get(propagate=False, interval=poll_s)
    if isinstance(out, dict):
        return out
    return {"status": "failed", "error": f"{type(out).__name__}: {out}"}


def _patch_independence(staged: Path, corr: dict, worst) -> None:
    """Record in a staged bundle's stats what the coordinator compared it with (as the local build records)."""
    import h5py

    with h5py.File(staged, "r+") as f:
        stats = json.loads(f.attrs["stats"])
        stats.setdefault("independence", {}).update(
            {"max_correlation_with": worst, "max_correlation": corr[worst] if worst else None,
             "compared_with": len(corr)})
        f.attrs["stats"] = json.dumps(stats, sort_keys=True)


def _check(staged: Path, cid: str, accepted: dict):
    """(forward, valid), {earlier case: correlation}, the most correlated one, of a staged bundle."""
    from .suites import field_correlation

    f, v = d.truth_of(staged, cid)
    corr = {other: field_correlation(f, v, of, ov) for other, (of, ov) in accepted.items()}
    return (f, v), corr, (max(corr, key=corr.get) if corr else None)


def _collect(app, name, spec, scenes, pending, skipped, out, out_arg, progress) -> dict:
    """Wait for every case in suite order, rebuilding a correlated one against the earlier cases."""
    from tqdm import tqdm

    from .bundle import BundleError
    from .pipeline import bundle_path
    from .suites import MAX_CORRELATION

    accepted, order = {}, []  # case id -> (forward, valid); [{"suite", "case_id"}] in suite order
    r = {"built": [], "failed": [], "beyond_model": [], "workers": set(), "rebuilt_for_independence": []}
    for sc in tqdm(scenes, desc=f"{name} ({'local processes' if isinstance(app, LocalPool) else 'distributed'})",
                   unit="case", disable=not progress):
        cid, final = sc.case_id, bundle_path(out, sc)
        ref = {"suite": sc.suite, "case_id": cid}
        if cid in skipped:
            try:
                accepted[cid] = d.truth_of(final, cid)
                order.append(ref)
            except (BundleError, OSError, KeyError) as exc:
                r["failed"].append({"case_id": cid,
                                    "error": f"existing bundle unreadable ({exc}); rebuild with --force"})
            continue
        res = _wait(pending[cid])
        if res["status"] == "built":
            try:
                fv, corr, worst = _check(d.staged_path(final), cid, accepted)
                if worst is not None and corr[worst] > MAX_CORRELATION:
                    log.info("case %s correlates %.3f with %s: built again against the %d earlier cases",
                             cid, corr[worst], worst, len(order))
                    r["rebuilt_for_independence"].append(cid)
                    known = _known_draws(d.staged_path(final), corr[worst], worst)
                    res = _wait(_send(app, _job(name, spec, sc, out_arg, compare_with=list(order), known=known)))
                    if res["status"] == "built":
                        fv = d.truth_of(d.staged_path(final), cid)
                else:
                    _patch_independence(d.staged_path(final), corr, worst)
            except (BundleError, OSError, KeyError) as exc:
                res = {**res, "status": "failed", "error": f"staged bundle unreadable: {exc}"}
        r["workers"].add(f"{res.get('host')}:{res.get('pid')}")
        if res["status"] == "built":
            accepted[cid] = fv
            order.append(ref)
            r["built"].append({"case_id": cid, "path": str(final), "time_s": res.get("time_s"),
                               "worker": f"{res.get('host')}:{res.get('pid')}"})
        elif res["status"] == "beyond_model":
            r["beyond_model"].append({"case_id": cid, "reason": res.get("error")})
        else:
            r["failed"].append({"case_id": cid, "error": res.get("error")})
    r["workers"] = sorted(r["workers"])
    return r


class _LocalResult:
    """A case built in a local worker process, waited for as a Celery result is."""

    def __init__(self, future):
        self.future = future

    def get(self, propagate: bool = False, interval: float = 0.5):
        """The task's status dict, or the exception that ended it (raised if ``propagate``)."""
        try:
            return self.future.result()
        except Exception as exc:  # a worker process that died (BrokenProcessPool) or raised
            if propagate:
                raise
            return exc


def _quiet_loggers() -> dict:
    """Loggers set above the root's level here (the CLI quiets library loggers), by name."""
    root = logging.getLogger().getEffectiveLevel()
    return {n: lg.level for n, lg in logging.root.manager.loggerDict.items()
            if isinstance(lg, logging.Logger) and lg.level > root}


def _log_like_parent(level: int, quiet: dict) -> None:
    """A local build process logs to stderr as the coordinator does, its pid in each line (a redraw is
    logged by the process that draws it)."""
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s[%(process)d]: %(message)s",
                        force=True)
    for name, lvl in quiet.items():
        logging.getLogger(name).setLevel(lvl)


class LocalPool:
    """``build-suite --jobs N``: the coordinator's queue as N worker processes on this machine.

    The same coordinator (suite order, independence checks, staged bundles renamed only once every
    case is in, manifests) with :func:`solver.distributed.build_case_job` run in a process pool
    instead of on a broker: the bundles are those of the one-process build. Processes are spawned
    (not forked), so each imports the solver afresh, as a build worker does; a suite registered at
    run time (``register_spec``) travels with each task's spec.

    A case is handed to a process only when one is free, and a case built again for independence
    (its job has ``compare_with``) goes before every case not started yet. The coordinator waits for
    that rebuild before it checks the next case, so in a FIFO queue it ran after all the others, alone:
    pelvis-v1 --jobs 2 spent its last 19 min on one such rebuild with the second process idle. The
    order in which cases start does not change a bundle (each is built from its own job)."""

    def __init__(self, jobs: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.jobs = int(jobs)
        root = logging.getLogger()
        self.executor = ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context("spawn"),
                                            initializer=_log_like_parent,
                                            initargs=(root.getEffectiveLevel(), _quiet_loggers()))
        self._heap, self._seq = [], itertools.count()  # (rank, sequence, args, result) of cases not started
        self._cv, self._free, self._closed = threading.Condition(), self.jobs, False
        self.started: list = []  # the jobs' case ids in the order they went to a process
        self._thread = threading.Thread(target=self._dispatch, name="physreg-local-pool", daemon=True)
        self._thread.start()

    def send_task(self, name: str, args=(), queue: str | None = None) -> _LocalResult:
        """Queue ``build_case_job(*args)`` for the next free process (``name`` and ``queue`` as Celery's,
        unused); a rebuild for independence (``compare_with`` set) goes first."""
        from concurrent.futures import Future

        out = Future()
        job = args[0] if args else {}
        rank = 0 if isinstance(job, dict) and job.get("compare_with") is not None else 1
        with self._cv:
            heapq.heappush(self._heap, (rank, next(self._seq), args, out))
            self._cv.notify_all()
        return _LocalResult(out)

    def _dispatch(self) -> None:
        """Hand the most urgent queued case to each process that falls free."""
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._closed or (self._free > 0 and self._heap))
                if self._closed:
                    return
                rank, _, args, out = heapq.heappop(self._heap)
                self._free -= 1
                self.started.append(args[0].get("case_id") if args and isinstance(args[0], dict) else None)
            if rank == 0:
                log.info("case %s built again for independence: started before the %d case(s) waiting",
                         self.started[-1], len(self._heap))
            if not out.set_running_or_notify_cancel():
                self._release()
                continue
            try:
                fut = self.executor.submit(d.build_case_job, *args)
            except Exception as exc:  # the pool is broken or shut down
                out.set_exception(exc)
                self._release()
                continue
            fut.add_done_callback(lambda f, out=out: self._finish(f, out))

    def _finish(self, fut, out) -> None:
        exc = fut.exception()
        if exc is not None:
            out.set_exception(exc)
        else:
            out.set_result(fut.result())
        self._release()

    def _release(self) -> None:
        with self._cv:
            self._free += 1
            self._cv.notify_all()

    def close(self) -> None:
        """Wait for the running cases and end the processes (cases not started are dropped)."""
        with self._cv:
            self._closed = True
            dropped = [item[3] for item in self._heap]
            self._heap.clear()
            self._cv.notify_all()
        for out in dropped:
            out.cancel()
        self._thread.join()
        self.executor.shutdown(wait=True, cancel_futures=True)


def build_suite_distributed(name: str, out_dir: str | Path | None = None, force: bool = False,
                            progress: bool = True, only: list[str] | None = None, public_only: bool = False,
                            app=None) -> dict:
    """Build suite ``name`` (both splits) on the build workers into ``out_dir/<suite>/<case_id>.h5``.

    As ``suites.build_suite``: existing bundles are skipped unless ``force``; the summary names where
    the hidden split's secret came from, never the secret; ``public_only`` builds the public split alone.
    Raises ``distributed.BrokerMissingError`` without ``PHYSREG_BROKER_URL`` (unless ``app``, e.g. a
    :class:`LocalPool`, is given), ``KeyError`` for an unknown suite. ``only``: build these case ids alone
    (compared with each other only; a subset writes no manifest), as benchmarks do.
    """
    from . import suites
    from .pipeline import bundle_path

    if name not in suites.SUITES:
        raise KeyError(f"unknown suite {name!r}; known suites: {', '.join(sorted(suites.SUITES))}")
    app = app if app is not None else d.client_app()
    out = Path(out_dir).resolve() if out_dir else suites.default_out_dir()
    if public_only:
        secret, source = None, "not built (public split only)"
    else:
        secret, source = suites.resolve_secret(out / f"{name}-test", force)
    local = isinstance(app, LocalPool)
    # None: each worker's own <PHYSREG_DATA_DIR>/cases (its mount); local processes share this one's
    out_arg = str(out) if (out_dir or local) else None
    log.info("hidden split %s-test: secret %s", name, source)
    scenes = suites.split_scenes(name, "train") + ([] if public_only else suites.split_scenes(name, "test", secret))
    if only is not None:
        unknown = set(only) - {sc.case_id for sc in scenes}
        if unknown:
            raise KeyError(f"suite {name!r} has no case {sorted(unknown)[0]!r}")
        scenes = [sc for sc in scenes if sc.case_id in set(only)]
    spec = d.spec_to_json(suites.SUITES[name])
    secret_file = d.write_secret(out, name, secret) if any(sc.split == "test" for sc in scenes) else None
    t0 = time.perf_counter()
    try:
        skipped = {sc.case_id for sc in scenes if bundle_path(out, sc).exists() and not force}
        pending = {sc.case_id: _send(app, _job(name, spec, sc, out_arg)) for sc in scenes if sc.case_id not in skipped}
        log.info("%s: %d case task(s) sent to %s, %d skipped (exist)", name, len(pending),
                 f"{app.jobs} local processes" if local else f"queue {d.queue_name()}", len(skipped))
        r = _collect(app, name, spec, scenes, pending, skipped, out, out_arg, progress)
    finally:
        if secret_file is not None:
            secret_file.unlink(missing_ok=True)
        app.close()
    for b in r["built"]:
        os.replace(d.staged_path(Path(b["path"])), b["path"])
    suite_names = sorted({sc.suite for sc in scenes})
    manifests = {}
    if not r["failed"] and only is None:
        for s in suite_names:
            ids = [sc.case_id for sc in scenes if sc.suite == s and not any(
                x["case_id"] == sc.case_id for x in r["beyond_model"])]
            left = [x["case_id"] for x in r["beyond_model"] if x["case_id"] in {sc.case_id for sc in scenes
                                                                               if sc.suite == s}]
            manifests[s] = str(d.write_manifest(out / s, s, ids, left))
    return {"suite": name, "out": str(out), "suites": suite_names, "n_cases": len(scenes), "built": r["built"],
            "secret_source": source, "skipped": [sc.case_id for sc in scenes if sc.case_id in skipped],
            "failed": r["failed"], "beyond_model": r["beyond_model"], "time_s": time.perf_counter() - t0,
            "distributed": not local, "queue": f"local ({app.jobs} processes)" if local else d.queue_name(),
            "workers": r["workers"], "manifests": manifests,
            "rebuilt_for_independence": r["rebuilt_for_independence"],
            "temp_files": d.sweep_temp([out / s for s in suite_names])}
