from __future__ import annotations

import logging
from typing import Literal

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response
from starlette.background import BackgroundTask

from ... import leaderboard as lb
from ...schemas import ErrorResponse, Leaderboard
from ..deps import ApiError, SessionFactoryDep

log = logging.getLogger(__name__)
router = APIRouter(prefix="/leaderboard", tags=["leaderboard"])
CSV_EXAMPLE = ("suite,region,metric,stat,unit,rank,kind,team,method,mean,std,display,cases_scored,cases_missing,"
               "mean_runtime_s\npelvis-v1,prostate,eps_abs,mean,mm,1,method,mylab,my-demons,0.41,0.05,"
               "0.410(0.050),6,0,12.5\n")


def board_response(body: bytes, fmt: str, suite: str, background: BackgroundTask | None = None) -> Response:
    """A rendered board body as a JSON or CSV (attachment) response."""
    if fmt == "csv":
        return Response(body, media_type="text/csv", background=background,
                        headers={"Content-Disposition": f'attachment; filename="{suite}-leaderboard.csv"'})
    return Response(body, media_type="application/json", background=background)


def suite_generation(factory, suite: str) -> int | None:
    """The suite's visibility generation, read from the database (every serve does this)."""
    from ... import crud

    with factory() as session:
        return crud.suite_generation(session, suite)


class FastPath:
    """ASGI middleware: a GET whose exact query string an earlier request validated, and whose board
    is in the cache, fresh and rendered under the suite's current visibility generation (one small
    database read, in the thread pool), gets the cached bytes before routing, dependencies and query
    validation run. Anything else (first sight of a query string, a miss, a stale entry, an error)
    goes through the route below, which is the one place that validates, renders and refreshes.
    """

    def __init__(self, app, path: str):
        self.app, self.path = app, path

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "GET" and scope["path"] == self.path:
            state = scope["app"].state
            cache: lb.BoardCache = state.board_cache
            key = cache.key_for_query(scope["query_string"])
            body = None
            if key is not None:
                gen = await run_in_threadpool(suite_generation, state.session_factory, key[0].suite)
                body = cache.get(key, gen)
            if body is not None:
                q, fmt = key
                await board_response(body, fmt, q.suite)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _render_once(cache: lb.BoardCache, key, factory, q: lb.Query, fmt: str) -> bytes:
    with cache.lock(key):
        body = cache.get(key, suite_generation(factory, q.suite))  # another request may have rendered it
        if body is None:
            body, score_gen, suite_gen = _render(factory, q, fmt)
            cache.put(key, score_gen, suite_gen, body)
        return body


def _refresh(cache: lb.BoardCache, key, factory, q: lb.Query, fmt: str) -> None:
    try:
        body, score_gen, suite_gen = _render(factory, q, fmt)
        cache.put(key, score_gen, suite_gen, body)
    except Exception:  # noqa: BLE001 - the stale entry stays until the generation or max_stale_s drops it
        log.exception("leaderboard refresh failed")
    finally:
        cache.end_refresh(key)


def _render(factory, q: lb.Query, fmt: str) -> tuple[bytes, int, int | None]:
    """(body, score generation, suite generation), both generations read *before* the board's query:
    a release or hide racing with the render then only makes the entry unusable sooner."""
    from ... import crud
    from ...scoring import scores_generation

    score_gen = scores_generation()
    with factory() as session:
        suite_gen = crud.suite_generation(session, q.suite)
        board = lb.build(session, q)
    if fmt == "csv":
        return lb.to_csv(board).encode(), score_gen, suite_gen
    return Leaderboard(**board).model_dump_json().encode(), score_gen, suite_gen


def _region_doc() -> str:
    from solver.scoring import REGIONS

    return ("a scored region: each organ of the case's label table (e.g. prostate, bladder, rectum), or "
            + "; ".join(f"`{r.name}`: {r.description}" for r in REGIONS.values())
            + ". An unknown region is a 422 listing the suite's regions.")


REGION_DOC = _region_doc()


@router.get("", response_model=Leaderboard, summary="Per-method aggregates over a suite's cases (JSON or CSV)",
            responses={200: {"content": {"text/csv": {"example": CSV_EXAMPLE}}},
                       403: {"model": ErrorResponse}, 404: {"model": ErrorResponse},
                       422: {"model": ErrorResponse}})
async def get_leaderboard(request: Request, factory: SessionFactoryDep,
                          suite: str = Query(..., examples=["pelvis-v1"]),
                          region: str = Query("domain", examples=["prostate"], description=REGION_DOC),
                          metric: str = Query("eps_abs", description="a METRICS name, or name_stat such as "
                                              "eps_abs_mean", examples=["eps_abs"]),
                          stat: Literal["mean", "std", "median", "p95", "max"] = "mean",
                          split: str | None = Query(None, examples=["test"]),
                          load_kind: str | None = Query(None, examples=["surface"]),
                          per_case: bool = Query(False, description="include per-case values (public or "
                                                 "released suites only)"),
                          format: Literal["json", "csv"] = "json"):
    """The leaderboard of a suite for one region, metric and statistic, from the board cache (a stale body is refreshed
    after the response)."""
    q = lb.Query(suite=suite, region=region, metric=metric, stat=stat, split=split, load_kind=load_kind,
                 per_case=per_case)
    cache: lb.BoardCache = request.app.state.board_cache
    key = (q, format)
    body, stale = cache.lookup(key, await run_in_threadpool(suite_generation, factory, suite))
    background = None
    if body is not None and stale and cache.begin_refresh(key):
        background = BackgroundTask(_refresh, cache, key, factory, q, format)  # serve stale, refresh after
    if body is None:
        try:
            body = await run_in_threadpool(_render_once, cache, key, factory, q, format)
        except lb.LeaderboardError as exc:
            status = {"unknown_suite": 404, "hidden_suite": 403}.get(exc.code, 422)
            raise ApiError(status, exc.code, exc.message, exc.hint) from exc
    cache.remember_query(request.scope["query_string"], key)  # FastPath serves this string from now on
    return board_response(body, format, suite, background)
