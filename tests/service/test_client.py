"""The SDK (sync and async) against a live server: typed answers, progress, cancel, typed errors, retries."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest

from kinopt.planning.format import PlanResponseModel
from kinopt.service.client import (
    ApiError,
    AsyncKinoptClient,
    AuthenticationError,
    ConflictError,
    InvalidRequestError,
    KinoptClient,
    NotFoundError,
    OutcomeUnknownError,
    ProtocolError,
    QueueFullError,
    RequestTimeoutError,
    TransportError,
)
from kinopt.service.models import JobEventModel, JobModel
from tests.conftest import lab_request
from tests.service.conftest import LiveServer, wait_state, walled_request


def test_sync_plan_and_job(live: LiveServer) -> None:
    with KinoptClient(live.url) as kc:
        assert kc.health()
        answer = kc.plan(lab_request())
        assert isinstance(answer, PlanResponseModel)
        assert answer.status == "optimal" and answer.certificate is not None and answer.certificate.passed

        job = kc.submit(lab_request())
        assert isinstance(job, JobModel) and job.state in ("queued", "running")
        seen: list[JobEventModel] = []
        done = kc.wait(job.id, progress=seen.append, timeout_s=120)
        assert done.state == "succeeded" and done.result is not None
        assert done.result.duration_s == pytest.approx(answer.duration_s, rel=0.2)
        assert [e.seq for e in seen] == list(range(1, len(seen) + 1))
        assert seen[-1].kind == "state" and seen[-1].data["state"] == "succeeded"
        assert any(e.kind == "final" for e in seen)
        assert kc.get(job.id).state == "succeeded"
        ids = [j.id for j in kc.iter_jobs(page_size=1)]
        assert job.id in ids and len(ids) == len(set(ids))
        assert "<html>" in kc.view(job.id)[:200]


def test_sync_errors_are_typed(live: LiveServer) -> None:
    bad = lab_request()
    bad["start"]["position"] = [2.5, 2.0, 1.0]  # inside pillar-a
    with KinoptClient(live.url) as kc:
        with pytest.raises(InvalidRequestError) as exc:
            kc.plan(bad)
        assert (exc.value.status, exc.value.code, exc.value.field) == (
            422,
            "start_in_collision",
            "start.position",
        )
        with pytest.raises(NotFoundError) as nf:
            kc.get("nope")
        assert nf.value.code == "not_found"
        with pytest.raises(ApiError):
            kc.cancel("nope")
        wrong = lab_request()
        wrong["options"]["budget_s"] = 100.0  # sync cap 30 s
        with pytest.raises(InvalidRequestError) as cap:
            kc.plan(wrong)
        assert (cap.value.code, cap.value.field) == ("budget_too_large", "options.budget_s")


def test_client_validates_locally() -> None:
    from pydantic import ValidationError

    body = lab_request()
    body["colour"] = "red"
    with KinoptClient("http://127.0.0.1:9", max_retries=0) as kc, pytest.raises(ValidationError):
        kc.submit(body)  # refused before anything is sent (nothing listens on port 9)


def test_sync_cancel(live: LiveServer) -> None:
    with KinoptClient(live.url) as kc:
        job = kc.submit(walled_request(30.0))
        for ev in kc.events(job.id):
            if ev.kind == "state" and ev.data["state"] == "running":
                break
        t0 = time.perf_counter()
        cancelled = kc.cancel(job.id)
        assert time.perf_counter() - t0 < 0.2 + 0.3  # the stop bound plus the HTTP round trip
        assert cancelled.state == "cancelled"
        with pytest.raises(ConflictError) as conflict:
            kc.cancel(_finished_job(kc))
        assert conflict.value.code == "job_finished"


def _finished_job(kc: KinoptClient) -> str:
    page = kc.list(limit=100, state="succeeded")
    assert page.items
    return page.items[0].id


class _SignalsQueueFull(httpx.BaseTransport):
    """The real HTTP transport, setting ``queue_full`` when an answer is a 429."""

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.queue_full = threading.Event()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if response.status_code == 429:
            self.queue_full.set()
        return response

    def close(self) -> None:
        self.inner.close()


def test_429_raises_after_retries_then_succeeds_with_back_off(live: LiveServer) -> None:
    with KinoptClient(live.url, max_retries=0) as kc:
        # 1 running + 2 waiting fill the queue. The first must have been taken by the worker before the
        # others are sent (on a loaded machine the worker may still be starting up): a queued first job
        # would leave no room for the third.
        blockers = [kc.submit(walled_request(30.0))]
        try:
            wait_state(live.url, blockers[0].id, {"running"})
            blockers += [kc.submit(walled_request(30.0)) for _ in range(2)]
            assert [kc.get(b.id).state for b in blockers[1:]] == ["queued", "queued"]
            with pytest.raises(QueueFullError) as exc:
                kc.submit(lab_request())
            assert exc.value.code == "queue_full" and exc.value.retry_after_s is not None

            # With retries, the client backs off until there is room: freed from another thread once the
            # patient client has been refused at least once.
            transport = _SignalsQueueFull()

            def free() -> None:
                assert transport.queue_full.wait(60.0), "the patient client was never refused"
                for b in reversed(blockers):  # the queued ones first: the worker takes none of them
                    httpx.post(f"{live.url}/v1/jobs/{b.id}/cancel", timeout=10.0)

            t = threading.Thread(target=free)
            t.start()
            with KinoptClient(
                live.url, max_retries=50, backoff_s=0.2, max_backoff_s=0.5, transport=transport
            ) as patient:
                job = patient.submit(lab_request())
            t.join()
            assert transport.queue_full.is_set()  # it was refused, then got in
            assert job.state in ("queued", "running")
            assert kc.wait(job.id, timeout_s=120).state == "succeeded"
        finally:
            for b in blockers:
                httpx.post(f"{live.url}/v1/jobs/{b.id}/cancel", timeout=10.0)


def test_retries_honour_503_then_give_up() -> None:
    calls: list[float] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(time.monotonic())
        return httpx.Response(
            503,
            headers={"Retry-After": "0"},
            json={"error": {"code": "shutting_down", "message": "bye", "field": None}},
        )

    transport = httpx.MockTransport(handler)
    with (
        KinoptClient("http://kinopt.test", max_retries=3, transport=transport) as kc,
        pytest.raises(ApiError) as exc,
    ):
        kc.get("x")
    assert len(calls) == 4 and exc.value.status == 503 and exc.value.code == "shutting_down"


def test_async_client(live: LiveServer) -> None:
    async def run() -> dict[str, Any]:
        async with AsyncKinoptClient(live.url) as kc:
            assert await kc.health()
            jobs = [await kc.submit(lab_request()) for _ in range(2)]
            kinds: list[str] = []
            done = await asyncio.gather(
                *(kc.wait(j.id, progress=lambda e: kinds.append(e.kind)) for j in jobs)
            )
            events = [e async for e in kc.events(jobs[0].id)]
            page = await kc.list(limit=1)
            with pytest.raises(NotFoundError):
                await kc.get("nope")
            return {"done": done, "kinds": kinds, "events": events, "page": page}

    out = asyncio.run(run())
    assert all(j.state == "succeeded" and j.result is not None for j in out["done"])
    assert out["kinds"].count("final") == 2
    assert out["events"][-1].data["state"] == "succeeded"
    assert len(out["page"].items) == 1 and out["page"].next_cursor is not None


def test_auth_error_is_typed(make_server: Any) -> None:
    srv = make_server(workers=1, KINOPT_API_KEYS="s3cret").start()
    with KinoptClient(srv.url) as anonymous:
        with pytest.raises(AuthenticationError) as exc:
            anonymous.list()
        assert exc.value.status == 401 and exc.value.code == "unauthorized"
        assert anonymous.health()  # /healthz stays public
    with KinoptClient(srv.url, api_key="s3cret") as kc:
        assert kc.list().items == []
        assert kc.plan(lab_request()).status == "optimal"


def test_cancel_and_delete_use_their_routes() -> None:
    seen: list[tuple[str, str]] = []
    job = {**_job("cancelled"), "started_at": None, "finished_at": "2026-12-15T00:00:01Z", "attempts": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append((request.method, request.url.path))
        if request.method == "POST":
            return httpx.Response(200, json=job)
        if request.url.path.endswith("/active"):  # a server that still cancels on DELETE (deprecated)
            return httpx.Response(200, json=job, headers={"Deprecation": "@1797292800"})
        return httpx.Response(204)

    async def run_async() -> None:
        async with AsyncKinoptClient("http://kinopt.test", transport=httpx.MockTransport(handler)) as kc:
            assert (await kc.cancel("j1")).state == "cancelled"
            assert await kc.delete("j1") is None
            with pytest.raises(ConflictError) as exc:
                await kc.delete("active")
            assert exc.value.code == "job_not_finished"

    with KinoptClient("http://kinopt.test", transport=httpx.MockTransport(handler)) as kc:
        assert kc.cancel("j1").state == "cancelled"
        assert kc.delete("j1") is None
        with pytest.raises(ConflictError) as exc:
            kc.delete("active")
        assert (exc.value.status, exc.value.code, exc.value.field) == (409, "job_not_finished", "job_id")
    asyncio.run(run_async())
    expected = [("POST", "/v1/jobs/j1/cancel"), ("DELETE", "/v1/jobs/j1"), ("DELETE", "/v1/jobs/active")]
    assert seen == expected * 2


def test_delete_a_finished_job(live: LiveServer) -> None:
    with KinoptClient(live.url) as kc:
        job = kc.submit(walled_request(30.0))
        assert kc.cancel(job.id).state == "cancelled"
        kc.delete(job.id)
        with pytest.raises(NotFoundError):
            kc.get(job.id)
        with pytest.raises(NotFoundError):
            kc.delete(job.id)


class _Recording(httpx.BaseTransport):
    """The real HTTP transport, recording each request's path and query."""

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.seen: list[tuple[str, str]] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.seen.append((request.url.path, str(request.url.query, "ascii")))
        return self.inner.handle_request(request)

    def close(self) -> None:
        self.inner.close()


class _AsyncRecording(httpx.AsyncBaseTransport):
    def __init__(self) -> None:
        self.inner = httpx.AsyncHTTPTransport()
        self.seen: list[tuple[str, str]] = []

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        self.seen.append((request.url.path, str(request.url.query, "ascii")))
        return await self.inner.handle_async_request(request)

    async def aclose(self) -> None:
        await self.inner.aclose()


def test_wait_without_progress_long_polls_the_job(live: LiveServer) -> None:
    transport = _Recording()
    with KinoptClient(live.url, transport=transport) as kc:
        job = kc.submit(lab_request())
        started = time.monotonic()
        done = kc.wait(job.id, timeout_s=120)
        took = time.monotonic() - started
    assert done.state == "succeeded" and done.result is not None and done.result.status == "optimal"
    polls = [q for path, q in transport.seen if path == f"/v1/jobs/{job.id}"]
    assert not any(path.endswith("/events") for path, _ in transport.seen)  # no event stream
    assert polls and all(q.startswith("wait_s=") for q in polls)
    assert len(polls) <= 1 + int(took // 30)  # one request per 30 s of waiting

    async def run() -> tuple[JobModel, list[tuple[str, str]]]:
        recording = _AsyncRecording()
        async with AsyncKinoptClient(live.url, transport=recording) as ak:
            job = await ak.submit(lab_request())
            return await ak.wait(job.id, timeout_s=120), recording.seen

    done, seen = asyncio.run(run())
    assert done.state == "succeeded" and done.result is not None
    assert not any(path.endswith("/events") for path, _ in seen)
    assert [q for path, q in seen if path == f"/v1/jobs/{done.id}"][0].startswith("wait_s=")


def _job(state: str) -> dict[str, Any]:
    return {
        "id": "j1",
        "state": state,
        "created_at": "2026-12-15T00:00:00Z",
        "started_at": "2026-12-15T00:00:00Z",
        "finished_at": None,
        "attempts": 1,
        "budget_s": 5.0,
        "plan_status": None,
        "error": None,
        "request": lab_request(),
        "result": None,
    }


def test_wait_follows_the_events_of_a_server_that_answers_a_long_poll_at_once() -> None:
    # A server without long polls (older than the SDK) ignores wait_s: the SDK then follows the job's events.
    seen: list[str] = []
    streamed = threading.Event()

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.url.path + ("?" + str(request.url.query, "ascii") if request.url.query else ""))
        if request.url.path.endswith("/events"):
            streamed.set()
            data = {"seq": 1, "kind": "state", "stage": "", "data": {"state": "succeeded"}, "wall_time": 0.0}
            text = f"id: 1\nevent: state\ndata: {json.dumps(data)}\n\n"
            return httpx.Response(200, text=text, headers={"Content-Type": "text/event-stream"})
        return httpx.Response(200, json=_job("succeeded" if streamed.is_set() else "running"))

    with KinoptClient("http://kinopt.test", transport=httpx.MockTransport(handler)) as kc:
        assert kc.wait("j1", timeout_s=60).state == "succeeded"
    assert seen == ["/v1/jobs/j1?wait_s=30.0", "/v1/jobs/j1/events?after=0", "/v1/jobs/j1"]

    seen.clear()
    streamed.clear()

    async def run() -> str:
        async with AsyncKinoptClient("http://kinopt.test", transport=httpx.MockTransport(handler)) as ak:
            return (await ak.wait("j1", timeout_s=60)).state

    assert asyncio.run(run()) == "succeeded"
    assert seen == ["/v1/jobs/j1?wait_s=30.0", "/v1/jobs/j1/events?after=0", "/v1/jobs/j1"]


def test_wait_past_its_timeout_is_a_typed_error() -> None:
    # A server honouring wait_s for a job that never finishes: each poll waits what it was asked.
    def handler(request: httpx.Request) -> httpx.Response:
        time.sleep(float(request.url.params.get("wait_s", "0")))
        return httpx.Response(200, json=_job("running"))

    with (
        KinoptClient("http://kinopt.test", transport=httpx.MockTransport(handler)) as kc,
        pytest.raises(ApiError) as exc,
    ):
        kc.wait("j1", timeout_s=0.2)
    assert exc.value.code == "wait_timeout"


def test_a_long_poll_outlasts_the_clients_own_timeout(live: LiveServer) -> None:
    # timeout_s bounds an HTTP exchange; a long poll's read waits its wait_s more (else: a read timeout).
    with KinoptClient(live.url, timeout_s=1.0, max_retries=0) as kc:
        job = kc.submit(walled_request(3.0))  # plans for its whole 3 s budget
        done = kc.wait(job.id, timeout_s=120)
    assert done.state == "succeeded" and done.plan_status == "no_solution"


def test_async_wait_past_its_timeout_is_a_typed_error() -> None:
    async def handler(request: httpx.Request) -> httpx.Response:
        await asyncio.sleep(float(request.url.params.get("wait_s", "0")))  # honours wait_s; never finishes
        return httpx.Response(200, json=_job("running"))

    async def run() -> None:
        async with AsyncKinoptClient("http://kinopt.test", transport=httpx.MockTransport(handler)) as ak:
            await ak.wait("j1", timeout_s=0.2)

    with pytest.raises(ApiError) as exc:
        asyncio.run(run())
    assert exc.value.code == "wait_timeout"


def test_the_async_client_has_every_method_of_the_sync_one() -> None:
    def public(cls: type) -> set[str]:
        return {n for n in dir(cls) if not n.startswith("_") and callable(getattr(cls, n))}

    assert public(KinoptClient) - public(AsyncKinoptClient) == set()


def test_async_batches_version_and_job_pages(live: LiveServer) -> None:
    async def run() -> dict[str, Any]:
        async with AsyncKinoptClient(live.url) as kc:
            version = await kc.version()
            batch = await kc.submit_batch(base=lab_request(), sweep={"seeds": [0, 1]})
            done = await kc.wait_batch(batch["id"], timeout_s=120.0)
            results = await kc.batch_results(batch["id"])
            jobs = [j async for j in kc.iter_jobs(page_size=1)]
            return {"version": version, "batch": batch, "done": done, "results": results, "jobs": jobs}

    out = asyncio.run(run())
    assert out["version"]["kinopt"] and out["version"]["casadi"]
    assert out["batch"]["total"] == 2 and out["done"]["finished"]
    assert [r["index"] for r in out["results"]] == [0, 1]
    assert all(r["state"] == "succeeded" and r["plan_status"] == "optimal" for r in out["results"])
    assert len(out["jobs"]) >= 2 and len({j.id for j in out["jobs"]}) == len(out["jobs"])  # paged, no repeats


# --- a POST is not sent twice (D05) -------------------------------------------------------------------------
def _batch_answer() -> dict[str, Any]:
    return {
        "id": "b1",
        "total": 2,
        "counts": {"queued": 2},
        "finished": False,
        "progress": 0.0,
        "job_ids": [],
    }


def _posts_fail_with(error: type[httpx.TransportError], failures: int) -> tuple[list[str], Any]:
    """A handler whose first ``failures`` requests fail with ``error``, then answer; and the calls it saw."""
    calls: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(f"{request.method} {request.url.path}")
        if len(calls) <= failures:
            raise error("the wire failed", request=request)
        if request.url.path == "/v1/batches":
            return httpx.Response(202, json=_batch_answer())
        return httpx.Response(200, json=_job("queued"))

    return calls, handler


POSTS: list[tuple[str, tuple[Any, ...], str]] = [
    ("submit", (lab_request(),), "/v1/jobs"),
    ("submit_batch", (None, lab_request(), {"seeds": [0, 1]}), "/v1/batches"),
    ("strike", ("p1", -1), "/v1/plans/p1/strike"),
    ("cancel", ("j1",), "/v1/jobs/j1/cancel"),
]


@pytest.mark.parametrize("error", [httpx.ReadTimeout, httpx.WriteTimeout, httpx.RemoteProtocolError])
@pytest.mark.parametrize(("method", "args", "path"), POSTS, ids=[p[0] for p in POSTS])
def test_a_post_that_may_have_reached_the_server_is_not_sent_again(
    error: type[httpx.TransportError], method: str, args: tuple[Any, ...], path: str
) -> None:
    calls, handler = _posts_fail_with(error, failures=1)
    with (
        KinoptClient(
            "http://kinopt.test", max_retries=3, backoff_s=0.0, transport=httpx.MockTransport(handler)
        ) as kc,
        pytest.raises(OutcomeUnknownError) as exc,
    ):
        getattr(kc, method)(*args)
    assert calls == [f"POST {path}"]  # once: the server may have stored it
    assert isinstance(exc.value, TransportError) and exc.value.status == 0
    assert (exc.value.code, exc.value.method, exc.value.path) == ("outcome_unknown", "POST", path)
    if method == "submit":
        assert "list()" in exc.value.message

    async def run() -> None:
        async with AsyncKinoptClient(
            "http://kinopt.test", max_retries=3, backoff_s=0.0, transport=httpx.MockTransport(handler)
        ) as ak:
            await getattr(ak, method)(*args)

    calls.clear()
    with pytest.raises(OutcomeUnknownError):
        asyncio.run(run())
    assert calls == [f"POST {path}"]


@pytest.mark.parametrize("error", [httpx.ConnectError, httpx.ConnectTimeout])
def test_a_post_that_never_reached_the_server_is_sent_again(error: type[httpx.TransportError]) -> None:
    calls, handler = _posts_fail_with(error, failures=2)
    with KinoptClient(
        "http://kinopt.test", max_retries=3, backoff_s=0.0, transport=httpx.MockTransport(handler)
    ) as kc:
        assert kc.submit(lab_request()).state == "queued"
        assert kc.submit_batch(base=lab_request(), sweep={"seeds": [0, 1]})["id"] == "b1"
    assert calls == ["POST /v1/jobs"] * 3 + ["POST /v1/batches"]

    async def run() -> str:
        async with AsyncKinoptClient(
            "http://kinopt.test", max_retries=3, backoff_s=0.0, transport=httpx.MockTransport(handler)
        ) as ak:
            return (await ak.submit(lab_request())).state

    calls.clear()
    assert asyncio.run(run()) == "queued"
    assert calls == ["POST /v1/jobs"] * 3


def test_gets_and_deletes_are_retried_after_a_read_timeout() -> None:
    calls, handler = _posts_fail_with(httpx.ReadTimeout, failures=100)
    with KinoptClient(
        "http://kinopt.test", max_retries=2, backoff_s=0.0, transport=httpx.MockTransport(handler)
    ) as kc:
        with pytest.raises(TransportError) as exc:
            kc.get("j1")
        assert exc.value.code == "unreachable" and not isinstance(exc.value, OutcomeUnknownError)
        with pytest.raises(TransportError):
            kc.delete("j1")
    assert calls == ["GET /v1/jobs/j1"] * 3 + ["DELETE /v1/jobs/j1"] * 3


# --- wait's time limit (D06, D10) ---------------------------------------------------------------------------
class _Silent(httpx.SyncByteStream):
    """An event stream that sends nothing: its read waits out the read timeout asked (at most 2 s), then fails
    as a socket's does."""

    def __init__(self, read_s: float) -> None:
        self.read_s = read_s

    def __iter__(self) -> Any:
        time.sleep(min(self.read_s, 2.0))
        raise httpx.ReadTimeout("nothing came")
        yield b""  # a generator


class _AsyncSilent(httpx.AsyncByteStream):
    def __init__(self, read_s: float) -> None:
        self.read_s = read_s

    async def __aiter__(self) -> Any:
        await asyncio.sleep(min(self.read_s, 2.0))
        raise httpx.ReadTimeout("nothing came")
        yield b""


def _queued_job_with_a_silent_stream(reads: list[float], stream: type) -> Any:
    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/events"):
            read = request.extensions["timeout"]["read"]
            reads.append(read)
            return httpx.Response(200, headers={"Content-Type": "text/event-stream"}, stream=stream(read))
        return httpx.Response(200, json=_job("queued"))

    return handler


def test_wait_with_progress_reads_the_events_no_longer_than_its_timeout() -> None:
    reads: list[float] = []
    seen: list[JobEventModel] = []
    handler = _queued_job_with_a_silent_stream(reads, _Silent)
    with (
        KinoptClient("http://kinopt.test", max_retries=0, transport=httpx.MockTransport(handler)) as kc,
        pytest.raises(RequestTimeoutError) as exc,
    ):
        kc.wait("j1", progress=seen.append, timeout_s=0.3)
    assert exc.value.code == "wait_timeout" and seen == []
    assert len(reads) == 1 and 0.0 < reads[0] <= 0.3  # the stream's read waited what was left, not 60 s


def test_async_wait_with_progress_reads_the_events_no_longer_than_its_timeout() -> None:
    reads: list[float] = []
    handler = _queued_job_with_a_silent_stream(reads, _AsyncSilent)

    async def run() -> None:
        async with AsyncKinoptClient(
            "http://kinopt.test", max_retries=0, transport=httpx.MockTransport(handler)
        ) as ak:
            await ak.wait("j1", progress=lambda ev: None, timeout_s=0.3)

    with pytest.raises(RequestTimeoutError) as exc:
        asyncio.run(run())
    assert exc.value.code == "wait_timeout"
    assert len(reads) == 1 and 0.0 < reads[0] <= 0.3


def test_wait_leaves_a_stream_of_keep_alives_at_its_timeout() -> None:
    sent: list[int] = []

    def keep_alives() -> Any:
        for n in range(200):  # 2 s of them, far past the 0.2 s timeout
            sent.append(n)
            time.sleep(0.01)
            yield b": keep-alive\n\n"

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/events"):
            return httpx.Response(200, headers={"Content-Type": "text/event-stream"}, content=keep_alives())
        return httpx.Response(200, json=_job("running"))

    with (
        KinoptClient("http://kinopt.test", max_retries=0, transport=httpx.MockTransport(handler)) as kc,
        pytest.raises(RequestTimeoutError),
    ):
        kc.wait("j1", progress=lambda ev: None, timeout_s=0.2)
    assert 0 < len(sent) < 200


def _finished_job_handler(calls: list[str]) -> Any:
    job = {**_job("succeeded"), "finished_at": "2026-12-15T00:00:01Z"}

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.url.path)
        if request.url.path.endswith("/events"):
            data = {"seq": 1, "kind": "state", "stage": "", "data": {"state": "succeeded"}, "wall_time": 0.0}
            return httpx.Response(
                200, text=f"data: {json.dumps(data)}\n\n", headers={"Content-Type": "text/event-stream"}
            )
        return httpx.Response(200, json=job)

    return handler


@pytest.mark.parametrize("timeout_s", [0.0, 0.001])
@pytest.mark.parametrize("with_progress", [False, True])
def test_wait_returns_a_finished_job_whatever_the_timeout(timeout_s: float, with_progress: bool) -> None:
    calls: list[str] = []
    transport = httpx.MockTransport(_finished_job_handler(calls))
    progress = (lambda ev: None) if with_progress else None
    with KinoptClient("http://kinopt.test", transport=transport) as kc:
        assert kc.wait("j1", progress=progress, timeout_s=timeout_s).state == "succeeded"

    async def run() -> str:
        async with AsyncKinoptClient("http://kinopt.test", transport=transport) as ak:
            return (await ak.wait("j1", progress=progress, timeout_s=timeout_s)).state

    assert asyncio.run(run()) == "succeeded"
    assert 2 <= len(calls) <= 4  # a look at the job each (and its events, if there was time)


# --- malformed answers (D13) --------------------------------------------------------------------------------
def _sse(data: str) -> httpx.Response:
    return httpx.Response(200, text=f"data: {data}\n\n", headers={"Content-Type": "text/event-stream"})


MALFORMED: dict[str, tuple[Callable[[], httpx.Response], str, tuple[Any, ...], int, str]] = {
    # case: (the answer, the method, its arguments, the status and excerpt the error carries)
    "200 not JSON": (lambda: httpx.Response(200, text="not json"), "get", ("j1",), 200, "not json"),
    "200 wrong shape": (lambda: httpx.Response(200, json={"foo": 1}), "get", ("j1",), 200, '{"foo":1}'),
    "302": (lambda: httpx.Response(302, headers={"Location": "http://elsewhere/"}), "get", ("j1",), 302, ""),
    "204": (lambda: httpx.Response(204), "get", ("j1",), 204, ""),
    "plan wrong shape": (
        lambda: httpx.Response(200, json={"foo": 1}),
        "plan",
        (lab_request(),),
        200,
        '{"foo":1}',
    ),
    "health a list": (lambda: httpx.Response(200, json=[1, 2]), "health", (), 200, "[1,2]"),
    "setpoints": (
        lambda: httpx.Response(200, json={"times": [1]}),
        "setpoints",
        ("j1",),
        200,
        '{"times":[1]}',
    ),
    "batch results": (lambda: httpx.Response(200, text="{bad\n"), "batch_results", ("b1",), 200, "{bad\n"),
    "batch no counts": (
        lambda: httpx.Response(200, json={"id": "b1"}),
        "wait_batch",
        ("b1",),
        200,
        '{"id":"b1"}',
    ),
    "event not JSON": (lambda: _sse("{bad json}"), "events", ("j1",), 200, "{bad json}"),
    "event unknown state": (
        lambda: _sse('{"seq":1,"kind":"state","stage":"job","data":{"state":"weird"},"wall_time":0}'),
        "events",
        ("j1",),
        200,
        '{"seq":1,"kind":"state","stage":"job","data":{"state":"weird"},"wall_time":0}',
    ),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_a_malformed_answer_is_a_protocol_error(case: str) -> None:
    answer, method, args, status, excerpt = MALFORMED[case]
    calls: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.url.path)
        return answer()

    transport = httpx.MockTransport(handler)
    with (
        KinoptClient("http://kinopt.test", max_retries=2, backoff_s=0.0, transport=transport) as kc,
        pytest.raises(ProtocolError) as exc,
    ):
        out = getattr(kc, method)(*args)
        if method == "events":
            list(out)
    assert isinstance(exc.value, ApiError)
    assert (exc.value.status, exc.value.code, exc.value.excerpt) == (status, "malformed_answer", excerpt)
    assert len(calls) == 1  # not retried

    async def run() -> None:
        async with AsyncKinoptClient(
            "http://kinopt.test", max_retries=2, backoff_s=0.0, transport=transport
        ) as ak:
            if method == "events":
                [ev async for ev in ak.events(*args)]
            else:
                await getattr(ak, method)(*args)

    with pytest.raises(ProtocolError) as aexc:
        asyncio.run(run())
    assert (aexc.value.status, aexc.value.excerpt) == (status, excerpt)
