"""The SDK (sync and async) against a live server: typed answers, progress, cancel, typed errors, retries."""

from __future__ import annotations

import asyncio
import json
import threading
import time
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
    QueueFullError,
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
