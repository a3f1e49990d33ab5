"""Typed Python clients of the kinopt service, sync (:class:`KinoptClient`) and async (:class:`AsyncKinoptClient`),
on httpx, speaking the format's and the service's own pydantic models (``planning.format``, ``service.models``).

    from kinopt.service.client import KinoptClient
    with KinoptClient("http://127.0.0.1:8000", api_key=None) as kc:
        answer = kc.plan(request)                       # PlanResponseModel (sync endpoint)
        job = kc.submit(request)                        # JobModel, state queued/running
        done = kc.wait(job.id)                          # JobModel once finished (long polls of GET /v1/jobs/{id})
        done = kc.wait(job.id, progress=print)          # the same, following its events (JobEventModel) by SSE
        sp = kc.setpoints(done.id, rate_hz=50, frame="ned")  # Setpoints: NumPy arrays (times, position, ...)
        kc.cancel(job.id)                               # JobModel, planner stopped
        kc.delete(done.id)                              # the finished job and its events are gone

429 (queue full) and 503 (restarting, worker died) are retried with exponential back-off, honouring the
server's ``Retry-After``; other error answers raise :class:`ApiError` subclasses carrying the server's
``code``, ``message`` and ``field``. A failed exchange is retried, except a POST that may have reached the
server (:class:`OutcomeUnknownError`); an answer not of the API's form is a :class:`ProtocolError`.
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import time
from collections.abc import AsyncIterator, Callable, Iterator, Mapping, Sequence
from os import PathLike
from types import TracebackType
from typing import Any, Self, TypeVar

import httpx

from kinopt.core.errors import ErrorDetail
from kinopt.core.setpoints import Setpoints
from kinopt.planning.format import MovingObstacleModel, PlanRequestModel, PlanResponseModel, StartModel
from kinopt.service.job import JobState
from kinopt.service.models import (
    AssetModel,
    JobEventModel,
    JobModel,
    JobPageModel,
    JobSummaryModel,
    ReplanRequestModel,
    ReplanResponseModel,
    StrikeRequest,
    StrikeResponse,
)


def _asset_payload(source: str | PathLike[str] | bytes, filename: str | None) -> tuple[bytes, str]:
    """(bytes, file name) of an asset given as a path or as bytes with its name."""
    if isinstance(source, bytes):
        if not filename:
            raise ValueError("give the filename of asset bytes (its extension names the format)")
        return source, filename
    with open(source, "rb") as fh:
        return fh.read(), filename or os.path.basename(os.fspath(source))


def _replan_body(
    time_s: float,
    state: StartModel,
    moving: Sequence[MovingObstacleModel | Mapping[str, Any]] | None,
    start_delay_s: float,
    deadline_s: float | None,
    seed: int,
) -> dict[str, Any]:
    """The replan body, validated here first so a bad one fails before any request is sent."""
    body = ReplanRequestModel.model_validate(
        {
            "time_s": time_s,
            "state": state,
            "moving_obstacles": moving,
            "start_delay_s": start_delay_s,
            "deadline_s": deadline_s,
            "seed": seed,
        }
    )
    return body.model_dump(mode="json")


def _setpoints_params(
    rate_hz: float, frame: str, part: str, origin_m: Sequence[float], rotation_deg: float
) -> dict[str, Any]:
    x, y, z = (float(v) for v in origin_m)
    return {
        "rate_hz": rate_hz,
        "frame": frame,
        "format": "json",
        "part": part,
        "origin_x_m": x,
        "origin_y_m": y,
        "origin_z_m": z,
        "rotation_deg": rotation_deg,
    }


RETRY_STATUSES = frozenset({429, 503})
Request = PlanRequestModel | Mapping[str, Any]
ProgressCallback = Callable[[JobEventModel], None]


# --- errors --------------------------------------------------------------------------------------------------
class ApiError(Exception):
    """An error answer of the service: HTTP status, machine code, message, offending field."""

    def __init__(
        self, status: int, code: str, message: str, field: str | None, retry_after_s: float | None = None
    ):
        super().__init__(f"{status} {code}: {message}" + (f" ({field})" if field else ""))
        self.status, self.code, self.message, self.field = status, code, message, field
        self.retry_after_s = retry_after_s


class AuthenticationError(ApiError):
    """401: no or wrong API key."""


class NotFoundError(ApiError):
    """404: no such job (or route)."""


class ConflictError(ApiError):
    """409: e.g. cancelling a job that already finished."""


class PayloadTooLargeError(ApiError):
    """413: the request body is above the server's limit."""


class InvalidRequestError(ApiError):
    """422: the request is invalid or above a server limit; ``code`` and ``field`` say which and where."""


class QueueFullError(ApiError):
    """429 after the retries ran out."""


class ServerError(ApiError):
    """5xx (after retries for 503)."""


class RequestTimeoutError(ApiError):
    """504, or :meth:`KinoptClient.wait` ran out of time (status 0)."""


class TransportError(ApiError):
    """The server could not be reached (status 0) after the retries."""


class OutcomeUnknownError(TransportError):
    """A POST (not idempotent: it submits, replans, strikes...) failed after it may have reached the server (a
    read timeout, a dropped connection): it is not sent again, and may have been applied. ``method`` and
    ``path`` name the request; the message says how to find out (a submitted job: :meth:`KinoptClient.list`)."""

    def __init__(self, method: str, path: str, reason: str):
        super().__init__(0, "outcome_unknown", f"{method} {path} may have been applied: {reason}", None)
        self.method, self.path = method, path


class ProtocolError(ApiError):
    """The server answered, but not as the API says (a proxy's page, a redirect, JSON of the wrong shape, an
    event that is no event): ``status`` is the answer's, ``excerpt`` the start of what it sent."""

    def __init__(self, status: int, what: str, excerpt: str):
        super().__init__(status, "malformed_answer", f"{what}: {excerpt!r}", None)
        self.excerpt = excerpt


_BY_STATUS: dict[int, type[ApiError]] = {
    401: AuthenticationError,
    404: NotFoundError,
    409: ConflictError,
    413: PayloadTooLargeError,
    422: InvalidRequestError,
    429: QueueFullError,
    504: RequestTimeoutError,
}


def _retry_after(r: httpx.Response) -> float | None:
    value = r.headers.get("retry-after")
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None


def error_from_response(r: httpx.Response) -> ApiError:
    try:
        error = ErrorDetail.from_dict(r.json()["error"])
    except (ValueError, KeyError, TypeError, AttributeError):  # not the service's envelope (a proxy's page)
        error = ErrorDetail(f"http_{r.status_code}", r.text[:200] or r.reason_phrase)
    cls = _BY_STATUS.get(r.status_code, ServerError if r.status_code >= 500 else ApiError)
    return cls(r.status_code, error.code, error.message, error.field, _retry_after(r))


# What a parser of an answer raises when it is not of the expected form (pydantic's ValidationError and
# json's JSONDecodeError are ValueErrors).
_MALFORMED = (ValueError, LookupError, TypeError, AttributeError)
T = TypeVar("T")


def _excerpt(text: str) -> str:
    return text[:200]


def _read(r: httpx.Response, parse: Callable[[Any], T], what: str = "not the expected JSON") -> T:
    """``parse`` of the answer's JSON; an answer that is not JSON or not of that form is a ProtocolError."""
    try:
        return parse(r.json())
    except _MALFORMED as exc:
        raise ProtocolError(r.status_code, what, _excerpt(r.text)) from exc


def _object(data: Any) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise TypeError(f"a JSON object expected, got {type(data).__name__}")
    return data


def _batch(data: Any) -> dict[str, Any]:
    """A batch record (``id``, ``total``, ``counts``, ``finished``...)."""
    rec = _object(data)
    missing = {"id", "counts", "finished"} - rec.keys()
    if missing:
        raise KeyError(f"no {', '.join(sorted(missing))}")
    return dict(rec)


def _unsent(exc: httpx.TransportError) -> bool:
    """Whether the failure proves that nothing of the request reached the server: no connection was made
    (refused, unresolvable, timed out connecting) or none was free in the pool."""
    return isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout | httpx.PoolTimeout)


def _outcome_unknown(method: str, path: str, exc: httpx.TransportError) -> OutcomeUnknownError:
    if path == "/v1/jobs":
        hint = "the job may be stored: look for it in list() / iter_jobs() (newest first) before submitting again"
    elif path == "/v1/batches":
        hint = "the batch may be stored: look for its jobs in list() / iter_jobs() before submitting again"
    else:
        hint = "check before sending it again"
    reason = f"{type(exc).__name__} ({exc}) after it was sent, so it is not sent again; {hint}"
    return OutcomeUnknownError(method, path, reason)


def _deleted(job_id: str, r: httpx.Response) -> None:
    """A DELETE's answer: 204 deleted. A 200 is a server that still cancels active jobs on DELETE
    (deprecated): the job was not finished, so it is not deleted; say so like a server that answers 409."""
    if r.status_code == 204:
        return
    message = f"job {job_id} was not finished: the server cancelled it instead (delete it now that it is)"
    raise ConflictError(409, "job_not_finished", message, "job_id")


def _body(request: Request) -> dict[str, Any]:
    if isinstance(request, PlanRequestModel):
        return request.model_dump(mode="json")
    return PlanRequestModel.model_validate(dict(request)).model_dump(mode="json")  # fail early, locally


def _event(data: list[str], status: int) -> JobEventModel:
    """One SSE event's data lines as the job event they carry (a state event's state checked too)."""
    text = "\n".join(data)
    try:
        ev = JobEventModel.model_validate(json.loads(text))
        if ev.kind == "state":
            JobState(ev.data["state"])
    except _MALFORMED as exc:
        raise ProtocolError(status, "not a job event", _excerpt(text)) from exc
    return ev


def _terminal(ev: JobEventModel) -> bool:
    return ev.kind == "state" and JobState(ev.data["state"]).terminal


def _parse_sse(lines: Iterator[str], status: int) -> Iterator[JobEventModel]:
    data: list[str] = []
    for line in lines:
        if line == "":
            if data:
                yield _event(data, status)
            data = []
        elif line.startswith("data:"):
            data.append(line[5:].lstrip(" "))
        # id:, event: and ": keep-alive" comments carry nothing the data does not


def _until(lines: Iterator[str], deadline: float | None) -> Iterator[str]:
    """The stream's lines until ``deadline`` (a keep-alive comment too is a line: a stream of nothing but
    keep-alives is left once the time is out)."""
    for line in lines:
        if _expired(deadline):
            return
        yield line


def _expired(deadline: float | None) -> bool:
    return deadline is not None and time.monotonic() >= deadline


# One long poll of ``wait`` (``GET /v1/jobs/{id}?wait_s=``; the server allows up to 50 s).
LONG_POLL_S = 30.0
# How long ``wait`` keeps reconnecting to a server it cannot reach [s]: a restart (SIGTERM, then a new
# process that re-queues the running jobs) takes 4 - 6 s on the 2-core development machine; the requests'
# own retries (``max_retries`` with back-off from ``backoff_s``) cover about 4 s.
RECONNECT_S = 60.0


def _batch_body(
    requests: Sequence[Request] | None, base: Request | None, sweep: Mapping[str, Any] | None
) -> dict[str, Any]:
    """The body of ``POST /v1/batches``: listed requests, or a base and a sweep."""
    body: dict[str, Any] = {}
    if requests is not None:
        body["requests"] = [_body(r) for r in requests]
    if base is not None:
        body["base"] = _body(base)
    if sweep is not None:
        body["sweep"] = dict(sweep)
    return body


def _result_lines(r: httpx.Response) -> list[dict[str, Any]]:
    """A batch's JSON-lines results, one dict per plan."""
    try:
        return [_object(json.loads(line)) for line in r.text.splitlines() if line.strip()]
    except _MALFORMED as exc:
        raise ProtocolError(r.status_code, "not JSON lines of results", _excerpt(r.text)) from exc


def _timed_out(job_id: str, timeout_s: float | None) -> RequestTimeoutError:
    return RequestTimeoutError(0, "wait_timeout", f"job {job_id} not finished after {timeout_s} s", None)


class _Base:
    def __init__(
        self,
        base_url: str,
        api_key: str | None,
        timeout_s: float,
        max_retries: int,
        backoff_s: float,
        max_backoff_s: float,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.timeout_s, self.max_retries = timeout_s, max_retries
        self.backoff_s, self.max_backoff_s = backoff_s, max_backoff_s

    def _delay(self, attempt: int, r: httpx.Response | None) -> float:
        """Back-off before retry ``attempt`` (0-based): the server's Retry-After if given, else exponential
        with full jitter, capped."""
        hinted = _retry_after(r) if r is not None else None
        if hinted is not None:
            return min(self.max_backoff_s, hinted)
        return random.uniform(0.0, min(self.max_backoff_s, self.backoff_s * 2**attempt))

    def _get_kw(self, wait_s: float) -> dict[str, Any]:
        """``GET /v1/jobs/{id}``'s arguments: a long poll of ``wait_s`` (reads wait that much longer)."""
        if wait_s <= 0:
            return {}
        return {
            "params": {"wait_s": wait_s},
            "timeout": httpx.Timeout(self.timeout_s, read=self.timeout_s + wait_s),
        }

    @staticmethod
    def _poll_s(deadline: float | None) -> float:
        """The next long poll's wait: ``LONG_POLL_S``, or what is left before ``deadline``."""
        return LONG_POLL_S if deadline is None else min(LONG_POLL_S, max(0.0, deadline - time.monotonic()))

    @staticmethod
    def _check(r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            raise error_from_response(r)
        if r.status_code >= 300:  # the API redirects nowhere (a proxy's login page, a wrong base_url)
            where = r.headers.get("location", "")
            raise ProtocolError(r.status_code, f"a redirect to {where!r}", _excerpt(r.text))
        return r

    def _give_up(self, method: str, path: str, exc: httpx.TransportError, attempt: int) -> ApiError | None:
        """The error to raise for a failed exchange, or None to try again: a POST is not idempotent, so it is
        sent again only when nothing of it can have reached the server."""
        if method == "POST" and not _unsent(exc):
            return _outcome_unknown(method, path, exc)
        if attempt >= self.max_retries:
            return TransportError(0, "unreachable", str(exc), None)
        return None

    def _stream_timeout(self, deadline: float | None) -> httpx.Timeout:
        """An event stream's timeouts: each read waits up to 60 s (keep-alives come every 15 s), or what is
        left before ``deadline``."""
        read = 60.0 if deadline is None else min(60.0, max(1e-3, deadline - time.monotonic()))
        return httpx.Timeout(self.timeout_s, read=read)


class KinoptClient(_Base):
    """Synchronous client. ``timeout_s`` bounds each HTTP exchange (a sync plan waits up to its budget more)."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        timeout_s: float = 30.0,
        max_retries: int = 5,
        backoff_s: float = 0.25,
        max_backoff_s: float = 10.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, api_key, timeout_s, max_retries, backoff_s, max_backoff_s)
        self._http = httpx.Client(
            base_url=self.base_url, headers=self.headers, timeout=timeout_s, transport=transport
        )

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        for attempt in range(self.max_retries + 1):
            try:
                r = self._http.request(method, path, **kw)
            except httpx.TransportError as exc:
                error = self._give_up(method, path, exc, attempt)
                if error is not None:
                    raise error from exc
                time.sleep(self._delay(attempt, None))
                continue
            if r.status_code not in RETRY_STATUSES or attempt == self.max_retries:
                return self._check(r)
            time.sleep(self._delay(attempt, r))
        raise AssertionError("unreachable")

    # --- API ---------------------------------------------------------------------------------------------
    def health(self) -> bool:
        return _read(self._request("GET", "/healthz"), lambda d: _object(d).get("status") == "ok")

    def version(self) -> dict[str, str]:
        return _read(self._request("GET", "/v1/version"), _object)

    def plan(self, request: Request) -> PlanResponseModel:
        """Plan synchronously (``POST /v1/plan``)."""
        body = _body(request)
        r = self._request(
            "POST", "/v1/plan", json=body, timeout=self.timeout_s + float(body["options"]["budget_s"])
        )
        return _read(r, PlanResponseModel.model_validate)

    def submit(self, request: Request) -> JobModel:
        """Submit a job (``POST /v1/jobs``); it is stored before this returns."""
        return _read(self._request("POST", "/v1/jobs", json=_body(request)), JobModel.model_validate)

    def get(self, job_id: str, wait_s: float = 0.0) -> JobModel:
        """The job. With ``wait_s`` > 0 a long poll: the server answers once the job is finished, or after
        ``wait_s`` (at most 50 s), with the job as it is then."""
        return _read(
            self._request("GET", f"/v1/jobs/{job_id}", **self._get_kw(wait_s)), JobModel.model_validate
        )

    # --- batches (``POST /v1/batches``: plain JSON, see service.routers.batches) ------------------------
    def submit_batch(
        self,
        requests: Sequence[Request] | None = None,
        base: Request | None = None,
        sweep: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Submit a batch: listed ``requests``, or a ``base`` request and a ``sweep`` (seeds, starts, goals,
        grid); all its jobs are stored before this returns. Returns the batch (id, total, counts)."""
        return _read(self._request("POST", "/v1/batches", json=_batch_body(requests, base, sweep)), _batch)

    def batch(self, batch_id: str) -> dict[str, Any]:
        """A batch's progress: ``counts`` by state, ``finished``."""
        return _read(self._request("GET", f"/v1/batches/{batch_id}"), _batch)

    def batch_results(self, batch_id: str) -> list[dict[str, Any]]:
        """One result line per plan, in the batch's order (``GET /v1/batches/{id}/results``)."""
        return _result_lines(self._request("GET", f"/v1/batches/{batch_id}/results"))

    def cancel_batch(self, batch_id: str) -> dict[str, Any]:
        """Cancel every job of the batch not yet finished (``POST /v1/batches/{id}/cancel``); the batch."""
        return _read(self._request("POST", f"/v1/batches/{batch_id}/cancel"), _batch)

    def wait_batch(self, batch_id: str, timeout_s: float = 3600.0, poll_s: float = 0.5) -> dict[str, Any]:
        """Poll the batch until it is finished; returns it (``TimeoutError`` past ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            rec = self.batch(batch_id)
            if rec["finished"]:
                return rec
            if time.monotonic() >= deadline:
                raise TimeoutError(f"batch {batch_id} not finished after {timeout_s} s")
            time.sleep(poll_s)

    def list(
        self, limit: int = 20, cursor: str | None = None, state: JobState | str | None = None
    ) -> JobPageModel:
        params: dict[str, Any] = {"limit": limit}
        if cursor:
            params["cursor"] = cursor
        if state:
            params["state"] = str(state)
        return _read(self._request("GET", "/v1/jobs", params=params), JobPageModel.model_validate)

    def iter_jobs(
        self, state: JobState | str | None = None, page_size: int = 50
    ) -> Iterator[JobSummaryModel]:
        """Every job (summaries), newest first, following the pages."""
        cursor: str | None = None
        while True:
            page = self.list(page_size, cursor, state)
            yield from page.items
            if page.next_cursor is None:
                return
            cursor = page.next_cursor

    def cancel(self, job_id: str) -> JobModel:
        """Cancel (``POST /v1/jobs/{id}/cancel``); returns once the planner stopped."""
        return _read(self._request("POST", f"/v1/jobs/{job_id}/cancel"), JobModel.model_validate)

    def delete(self, job_id: str) -> None:
        """Delete a finished job and its events (``DELETE /v1/jobs/{id}``). A queued or running job raises
        :class:`ConflictError` ``job_not_finished`` (a server that still cancels on DELETE has cancelled it:
        delete it again)."""
        _deleted(job_id, self._request("DELETE", f"/v1/jobs/{job_id}"))

    def strike(
        self, plan_id: str, sign: int, state: StartModel | None = None, time_s: float | None = None
    ) -> StrikeResponse:
        """A rope struck the drone flying contingency plan ``plan_id`` (a job id): the branch for ``sign``, or a
        re-solve from the measured ``state``."""
        body = StrikeRequest(sign=sign, state=state, time_s=time_s)  # type: ignore[arg-type]
        resp = self._request("POST", f"/v1/plans/{plan_id}/strike", json=body.model_dump(mode="json"))
        return _read(resp, StrikeResponse.model_validate)

    def setpoints(
        self,
        job_id: str,
        rate_hz: float = 50.0,
        frame: str = "lab",
        part: str = "trajectory",
        origin_m: Sequence[float] = (0.0, 0.0, 0.0),
        rotation_deg: float = 0.0,
    ) -> Setpoints:
        """The job's verified trajectory (or seed, or contingency branch ``part``) sampled at ``rate_hz`` in
        ``frame`` (``lab``, ``enu``, ``ned``; the autopilot's local origin at ``origin_m`` in lab coordinates):
        :class:`~kinopt.core.setpoints.Setpoints`, NumPy arrays on the plan clock."""
        params = _setpoints_params(rate_hz, frame, part, origin_m, rotation_deg)
        resp = self._request("GET", f"/v1/jobs/{job_id}/setpoints", params=params)
        return _read(resp, Setpoints.from_dict)

    def replan(
        self,
        plan_id: str,
        time_s: float,
        state: StartModel,
        moving_obstacles: Sequence[MovingObstacleModel | Mapping[str, Any]] | None = None,
        start_delay_s: float = 0.4,
        deadline_s: float | None = None,
        seed: int = 0,
    ) -> ReplanResponseModel:
        """Replan from the state predicted ``start_delay_s`` ahead along plan ``plan_id`` (a job id or an earlier
        replan's ``plan_id``) with updated obstacle predictions (plan clock); the answer's ``plan_id`` is the new
        plan to replan from next. ``plan.status`` is ``escape`` when no plan to the goal was found in time."""
        body = _replan_body(time_s, state, moving_obstacles, start_delay_s, deadline_s, seed)
        resp = self._request("POST", f"/v1/plans/{plan_id}/replan", json=body)
        return _read(resp, ReplanResponseModel.model_validate)

    def events(self, job_id: str, after: int = 0) -> Iterator[JobEventModel]:
        """The job's events as they come (SSE), ending after its terminal state; reconnects on a dropped
        stream, resuming after the last event seen."""
        return self._events(job_id, after, None)

    def _events(self, job_id: str, after: int, deadline: float | None) -> Iterator[JobEventModel]:
        """:meth:`events`, also ending (without a terminal state) once ``deadline`` is past: no read waits
        beyond it."""
        seen, attempt = after, 0
        while not _expired(deadline):
            try:
                with self._http.stream(
                    "GET",
                    f"/v1/jobs/{job_id}/events",
                    params={"after": seen},
                    timeout=self._stream_timeout(deadline),
                ) as r:
                    if r.status_code >= 300:
                        r.read()
                        if r.status_code in RETRY_STATUSES and attempt < self.max_retries:
                            time.sleep(self._delay(attempt, r))
                            attempt += 1
                            continue
                        self._check(r)
                    for ev in _parse_sse(_until(r.iter_lines(), deadline), r.status_code):
                        seen, attempt = ev.seq, 0
                        yield ev
                        if _terminal(ev):
                            return
            except httpx.TransportError as exc:
                if _expired(deadline):
                    return
                if attempt >= self.max_retries:
                    raise TransportError(0, "unreachable", str(exc), None) from exc
                time.sleep(self._delay(attempt, None))
                attempt += 1
                continue
            if _expired(deadline):
                return
            # The stream ended without a terminal state: the job finished at or before the cursor (nothing
            # left to send), or the server is shutting down (resume after the last event).
            if self.get(job_id).state.terminal:
                return
            if attempt >= self.max_retries:
                raise TransportError(
                    0, "stream_ended", "the event stream ended before the job finished", None
                )
            time.sleep(self._delay(attempt, None))
            attempt += 1

    def wait(
        self,
        job_id: str,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
        reconnect_s: float = RECONNECT_S,
    ) -> JobModel:
        """The job once it is finished (:class:`RequestTimeoutError` past ``timeout_s``; a job finished by
        then is returned, whatever the timeout). Without ``progress``: long polls (``get(job_id, wait_s=...)``,
        one request per 30 s). With ``progress``, or from a server that answers a long poll early (an older
        one, or one shutting down): its events (SSE), each given to ``progress`` once, the stream's reads
        waiting no longer than the time left. A poll refused with 429 or 503 is retried with back-off
        (``max_retries``), which can take it past ``timeout_s`` (the async client cancels at ``timeout_s``
        itself). A server that cannot be reached (a restart) is tried again for up to ``reconnect_s`` [s]
        without an answer, then :class:`TransportError`."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        seen, polling, down_since = 0, progress is None, None
        while True:
            try:
                while polling:
                    wait_s, asked = self._poll_s(deadline), time.monotonic()
                    job = self.get(job_id, wait_s)
                    down_since = None
                    if job.state.terminal:
                        return job
                    if _expired(deadline):
                        raise _timed_out(job_id, timeout_s)
                    if time.monotonic() - asked < wait_s / 2:
                        polling = False
                for ev in self._events(job_id, seen, deadline):
                    seen, down_since = ev.seq, None
                    if progress is not None:
                        progress(ev)
                job = self.get(job_id)  # finished, or the time ran out
                if job.state.terminal:
                    return job
                raise _timed_out(job_id, timeout_s)
            except TransportError:
                now = time.monotonic()
                down_since = now if down_since is None else down_since
                if now - down_since >= reconnect_s or _expired(deadline):
                    raise
                time.sleep(min(self.max_backoff_s, 1.0))

    def view(self, job_id: str) -> str:
        """The job's self-contained 3-D viewer page (HTML)."""
        return self._request("GET", f"/v1/jobs/{job_id}/view").text

    def upload_asset(self, source: str | PathLike[str] | bytes, filename: str | None = None) -> AssetModel:
        """Upload a mesh, cloud or OctoMap (a path, or bytes with ``filename``, whose extension names the
        format) once; reference it in requests by the returned ``id`` (``"asset_id"``)."""
        data, name = _asset_payload(source, filename)
        r = self._request(
            "POST",
            "/v1/assets",
            params={"filename": name},
            content=data,
            headers={"Content-Type": "application/octet-stream"},
        )
        return _read(r, AssetModel.model_validate)

    def get_asset(self, asset_id: str) -> AssetModel:
        return _read(self._request("GET", f"/v1/assets/{asset_id}"), AssetModel.model_validate)

    def delete_asset(self, asset_id: str) -> None:
        self._request("DELETE", f"/v1/assets/{asset_id}")


class AsyncKinoptClient(_Base):
    """The same API for asyncio (``await``; ``async for ev in client.events(job_id)``)."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        timeout_s: float = 30.0,
        max_retries: int = 5,
        backoff_s: float = 0.25,
        max_backoff_s: float = 10.0,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, api_key, timeout_s, max_retries, backoff_s, max_backoff_s)
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=self.headers, timeout=timeout_s, transport=transport
        )

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        for attempt in range(self.max_retries + 1):
            try:
                r = await self._http.request(method, path, **kw)
            except httpx.TransportError as exc:
                error = self._give_up(method, path, exc, attempt)
                if error is not None:
                    raise error from exc
                await asyncio.sleep(self._delay(attempt, None))
                continue
            if r.status_code not in RETRY_STATUSES or attempt == self.max_retries:
                return self._check(r)
            await asyncio.sleep(self._delay(attempt, r))
        raise AssertionError("unreachable")

    async def health(self) -> bool:
        return _read(await self._request("GET", "/healthz"), lambda d: _object(d).get("status") == "ok")

    async def version(self) -> dict[str, str]:
        return _read(await self._request("GET", "/v1/version"), _object)

    async def submit_batch(
        self,
        requests: Sequence[Request] | None = None,
        base: Request | None = None,
        sweep: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Submit a batch (see :meth:`KinoptClient.submit_batch`)."""
        r = await self._request("POST", "/v1/batches", json=_batch_body(requests, base, sweep))
        return _read(r, _batch)

    async def batch(self, batch_id: str) -> dict[str, Any]:
        return _read(await self._request("GET", f"/v1/batches/{batch_id}"), _batch)

    async def batch_results(self, batch_id: str) -> list[dict[str, Any]]:
        return _result_lines(await self._request("GET", f"/v1/batches/{batch_id}/results"))

    async def cancel_batch(self, batch_id: str) -> dict[str, Any]:
        return _read(await self._request("POST", f"/v1/batches/{batch_id}/cancel"), _batch)

    async def wait_batch(
        self, batch_id: str, timeout_s: float = 3600.0, poll_s: float = 0.5
    ) -> dict[str, Any]:
        """Poll the batch until it is finished (``TimeoutError`` past ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            rec = await self.batch(batch_id)
            if rec["finished"]:
                return rec
            if time.monotonic() >= deadline:
                raise TimeoutError(f"batch {batch_id} not finished after {timeout_s} s")
            await asyncio.sleep(poll_s)

    async def iter_jobs(
        self, state: JobState | str | None = None, page_size: int = 50
    ) -> AsyncIterator[JobSummaryModel]:
        """Every job (summaries), newest first, following the pages (``async for``)."""
        cursor: str | None = None
        while True:
            page = await self.list(page_size, cursor, state)
            for item in page.items:
                yield item
            if page.next_cursor is None:
                return
            cursor = page.next_cursor

    async def plan(self, request: Request) -> PlanResponseModel:
        body = _body(request)
        r = await self._request(
            "POST", "/v1/plan", json=body, timeout=self.timeout_s + float(body["options"]["budget_s"])
        )
        return _read(r, PlanResponseModel.model_validate)

    async def submit(self, request: Request) -> JobModel:
        return _read(await self._request("POST", "/v1/jobs", json=_body(request)), JobModel.model_validate)

    async def get(self, job_id: str, wait_s: float = 0.0) -> JobModel:
        """The job; with ``wait_s`` > 0 a long poll (see :meth:`KinoptClient.get`)."""
        r = await self._request("GET", f"/v1/jobs/{job_id}", **self._get_kw(wait_s))
        return _read(r, JobModel.model_validate)

    async def list(
        self, limit: int = 20, cursor: str | None = None, state: JobState | str | None = None
    ) -> JobPageModel:
        params: dict[str, Any] = {"limit": limit}
        if cursor:
            params["cursor"] = cursor
        if state:
            params["state"] = str(state)
        return _read(await self._request("GET", "/v1/jobs", params=params), JobPageModel.model_validate)

    async def cancel(self, job_id: str) -> JobModel:
        return _read(await self._request("POST", f"/v1/jobs/{job_id}/cancel"), JobModel.model_validate)

    async def delete(self, job_id: str) -> None:
        _deleted(job_id, await self._request("DELETE", f"/v1/jobs/{job_id}"))

    async def strike(
        self, plan_id: str, sign: int, state: StartModel | None = None, time_s: float | None = None
    ) -> StrikeResponse:
        body = StrikeRequest(sign=sign, state=state, time_s=time_s)  # type: ignore[arg-type]
        resp = await self._request("POST", f"/v1/plans/{plan_id}/strike", json=body.model_dump(mode="json"))
        return _read(resp, StrikeResponse.model_validate)

    async def setpoints(
        self,
        job_id: str,
        rate_hz: float = 50.0,
        frame: str = "lab",
        part: str = "trajectory",
        origin_m: Sequence[float] = (0.0, 0.0, 0.0),
        rotation_deg: float = 0.0,
    ) -> Setpoints:
        """As :meth:`KinoptClient.setpoints`."""
        params = _setpoints_params(rate_hz, frame, part, origin_m, rotation_deg)
        resp = await self._request("GET", f"/v1/jobs/{job_id}/setpoints", params=params)
        return _read(resp, Setpoints.from_dict)

    async def replan(
        self,
        plan_id: str,
        time_s: float,
        state: StartModel,
        moving_obstacles: Sequence[MovingObstacleModel | Mapping[str, Any]] | None = None,
        start_delay_s: float = 0.4,
        deadline_s: float | None = None,
        seed: int = 0,
    ) -> ReplanResponseModel:
        body = _replan_body(time_s, state, moving_obstacles, start_delay_s, deadline_s, seed)
        resp = await self._request("POST", f"/v1/plans/{plan_id}/replan", json=body)
        return _read(resp, ReplanResponseModel.model_validate)

    async def events(self, job_id: str, after: int = 0) -> AsyncIterator[JobEventModel]:
        """The job's events (see :meth:`KinoptClient.events`)."""
        async for ev in self._events(job_id, after, None):
            yield ev

    async def _events(self, job_id: str, after: int, deadline: float | None) -> AsyncIterator[JobEventModel]:
        """:meth:`events`, also ending once ``deadline`` is past (see :meth:`KinoptClient._events`)."""
        seen, attempt = after, 0
        while not _expired(deadline):
            try:
                async with self._http.stream(
                    "GET",
                    f"/v1/jobs/{job_id}/events",
                    params={"after": seen},
                    timeout=self._stream_timeout(deadline),
                ) as r:
                    if r.status_code >= 300:
                        await r.aread()
                        if r.status_code in RETRY_STATUSES and attempt < self.max_retries:
                            await asyncio.sleep(self._delay(attempt, r))
                            attempt += 1
                            continue
                        self._check(r)
                    data: list[str] = []
                    async for line in r.aiter_lines():
                        if _expired(deadline):
                            return
                        if line == "":
                            if not data:
                                continue
                            ev = _event(data, r.status_code)
                            data = []
                            seen, attempt = ev.seq, 0
                            yield ev
                            if _terminal(ev):
                                return
                        elif line.startswith("data:"):
                            data.append(line[5:].lstrip(" "))
            except httpx.TransportError as exc:
                if _expired(deadline):
                    return
                if attempt >= self.max_retries:
                    raise TransportError(0, "unreachable", str(exc), None) from exc
                await asyncio.sleep(self._delay(attempt, None))
                attempt += 1
                continue
            if _expired(deadline):
                return
            if (await self.get(job_id)).state.terminal:  # finished at or before the cursor
                return
            if attempt >= self.max_retries:
                raise TransportError(
                    0, "stream_ended", "the event stream ended before the job finished", None
                )
            await asyncio.sleep(self._delay(attempt, None))
            attempt += 1

    async def wait(
        self,
        job_id: str,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
        reconnect_s: float = RECONNECT_S,
    ) -> JobModel:
        """The job once it is finished: long polls, or its events with ``progress``, through a server restart
        of up to ``reconnect_s`` (see :meth:`KinoptClient.wait`). Cancelled at ``timeout_s``; then one last
        look at the job (one request, not retried) returns it if it is finished, whatever the timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s

        async def follow() -> JobModel:
            seen, polling, down_since = 0, progress is None, None
            while True:
                try:
                    while polling:
                        wait_s, asked = self._poll_s(deadline), time.monotonic()
                        job = await self.get(job_id, wait_s)
                        down_since = None
                        if job.state.terminal:
                            return job
                        if _expired(deadline):
                            raise TimeoutError
                        if time.monotonic() - asked < wait_s / 2:
                            polling = False
                    async for ev in self._events(job_id, seen, deadline):
                        seen, down_since = ev.seq, None
                        if progress is not None:
                            progress(ev)
                    job = await self.get(job_id)  # finished, or the time ran out
                    if job.state.terminal:
                        return job
                    raise TimeoutError
                except TransportError:
                    now = time.monotonic()
                    down_since = now if down_since is None else down_since
                    if now - down_since >= reconnect_s:
                        raise
                    await asyncio.sleep(min(self.max_backoff_s, 1.0))

        try:
            return await asyncio.wait_for(follow(), timeout_s)
        except TimeoutError:
            finished = await self._finished(job_id)
            if finished is None:
                raise _timed_out(job_id, timeout_s) from None
            return finished

    async def _finished(self, job_id: str) -> JobModel | None:
        """The job if it is finished now (one plain GET, not retried), else None."""
        try:
            r = self._check(await self._http.request("GET", f"/v1/jobs/{job_id}"))
        except (httpx.HTTPError, ApiError):
            return None
        job = _read(r, JobModel.model_validate)
        return job if job.state.terminal else None

    async def view(self, job_id: str) -> str:
        return (await self._request("GET", f"/v1/jobs/{job_id}/view")).text

    async def upload_asset(
        self, source: str | PathLike[str] | bytes, filename: str | None = None
    ) -> AssetModel:
        data, name = _asset_payload(source, filename)
        r = await self._request(
            "POST",
            "/v1/assets",
            params={"filename": name},
            content=data,
            headers={"Content-Type": "application/octet-stream"},
        )
        return _read(r, AssetModel.model_validate)

    async def get_asset(self, asset_id: str) -> AssetModel:
        return _read(await self._request("GET", f"/v1/assets/{asset_id}"), AssetModel.model_validate)

    async def delete_asset(self, asset_id: str) -> None:
        await self._request("DELETE", f"/v1/assets/{asset_id}")
