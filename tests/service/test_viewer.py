"""`kinopt plot plan.json --html view.html`: a self-contained page that draws in headless chromium."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kinopt.planning.format import PlanRequestModel, PlanResponseModel
from kinopt.service.cli import main
from kinopt.service.viewer import build_figure
from tests.conftest import LAB_JSON, lab_request, lab_request_with, walker_request
from tests.service.conftest import check_viewer_page


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("plot")
    request, out = folder / "lab.json", folder / "plan.json"
    request.write_text(json.dumps(lab_request_with(options__seed_skip_gap=None)))
    assert main(["plan", str(request), "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_plan_file_carries_its_request(plan_file: Path) -> None:
    doc = json.loads(plan_file.read_text())
    assert doc["request"] == PlanRequestModel.model_validate(
        lab_request_with(options__seed_skip_gap=None)
    ).model_dump(mode="json")
    assert doc["seed"] is not None
    PlanResponseModel.model_validate(doc)


@pytest.mark.live
def test_plot_html_draws_in_chromium(
    plan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    html, png = tmp_path / "view.html", tmp_path / "view.png"
    assert main(["plot", str(plan_file), "--html", str(html), "--png", str(png)]) == 0
    assert f"wrote {html}" in capsys.readouterr().out
    assert (
        "plotly.js v" in html.read_text()[:20_000]
    )  # the library is inline; check_viewer_page sees no fetch
    assert png.read_bytes().startswith(b"\x89PNG")
    info = check_viewer_page(html.as_uri(), expect_traces=12)
    assert info["sliders"] == 1 and info["frames"] >= 50
    final = json.loads(plan_file.read_text())["trajectory"]["states"][-1]
    assert info["vehicle_at_end"] == pytest.approx(final[:3], abs=1e-6)


@pytest.mark.slow
def test_plot_bare_answer_needs_the_request(
    plan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bare = tmp_path / "answer.json"
    doc = json.loads(plan_file.read_text())
    del doc["request"]
    bare.write_text(json.dumps(doc))
    assert main(["plot", str(bare), "--html", str(tmp_path / "v.html")]) == 2
    assert "holds no request" in capsys.readouterr().err
    assert main(["plot", str(bare), "--request", str(LAB_JSON), "--html", str(tmp_path / "v.html")]) == 0
    assert main(["plot", str(bare), "--request", str(LAB_JSON)]) == 2  # nothing to write
    assert "nothing to write" in capsys.readouterr().err


def test_figure_without_a_plan_shows_the_scene() -> None:
    fig = build_figure(PlanRequestModel.model_validate(lab_request()), None)
    names = [t.name for t in fig.data]
    assert names[:1] == ["room"] and "goal" in names and "start" in names
    assert {"pillar-a", "pillar-b", "pillar-c", "workbench", "shelf", "lamp"} <= set(names)
    assert not fig.frames  # nothing moves


ROPE_PLAN = (
    Path(__file__).resolve().parent / "data" / "rope_plan.json"
)  # `kinopt plan examples/rope_lab.json --out`


@pytest.mark.live
def test_rope_plane_and_branches_drawn_in_chromium(tmp_path: Path) -> None:
    doc = json.loads(ROPE_PLAN.read_text())
    request, answer = PlanRequestModel.model_validate(doc["request"]), PlanResponseModel.model_validate(doc)
    assert answer.contingency is not None
    names = [t.name for t in build_figure(request, answer).data]
    assert "rope plane" in names
    branches = [n for n in names if n.startswith("branch ")]
    assert [b.split(" (")[0] for b in branches] == [f"branch {b.name}" for b in answer.contingency.branches]
    html = tmp_path / "rope.html"
    assert main(["plot", str(ROPE_PLAN), "--html", str(html)]) == 0
    check_viewer_page(html.as_uri(), expect_traces=len(names))


@pytest.mark.live
def test_moving_obstacles_move_with_the_slider(tmp_path: Path) -> None:
    out = tmp_path / "walker.json"
    assert main(["plan", str(_write_request(tmp_path)), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    request, answer = PlanRequestModel.model_validate(doc["request"]), PlanResponseModel.model_validate(doc)
    fig = build_figure(request, answer)
    names = [t.name for t in fig.data]
    k = names.index("walker")
    first, last = fig.frames[0], fig.frames[-1]
    assert k in first.traces and k in last.traces
    x0 = np.mean(first.data[list(first.traces).index(k)].x)
    x1 = np.mean(last.data[list(last.traces).index(k)].x)
    # 0.5 m/s along +x for the whole flight.
    assert x1 - x0 == pytest.approx(0.5 * answer.duration_s, abs=0.05)  # type: ignore[operator]
    html = tmp_path / "walker.html"
    assert main(["plot", str(out), "--html", str(html)]) == 0
    check_viewer_page(html.as_uri(), expect_traces=len(names))


def _write_request(tmp_path: Path) -> Path:
    path = tmp_path / "walker_request.json"
    path.write_text(json.dumps(walker_request()))
    return path


def _rope_page() -> tuple[str, int]:
    from kinopt.service.viewer import render_html

    doc = json.loads(ROPE_PLAN.read_text())
    request, answer = PlanRequestModel.model_validate(doc["request"]), PlanResponseModel.model_validate(doc)
    return render_html(request, answer), len(build_figure(request, answer).data)


def test_the_viewer_policy_allows_only_its_own_scripts_and_no_fetch() -> None:
    from kinopt.service.viewer import content_security_policy

    page, _ = _rope_page()
    csp = content_security_policy(page)
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["default-src"] == "'none'" and directives["connect-src"] == "'none'"
    assert directives["frame-ancestors"] == "'none'"
    scripts = directives["script-src"].split()
    assert len(scripts) >= 2 and all(s.startswith("'sha256-") for s in scripts)  # no 'unsafe-inline'


@pytest.mark.live
def test_the_viewer_draws_under_its_content_security_policy_in_chromium() -> None:
    # As GET /v1/jobs/{id}/view serves it: the page with its policy header. A violation is a console error,
    # which check_viewer_page fails on.
    from kinopt.service.viewer import content_security_policy

    page, traces = _rope_page()
    headers = {
        "content-type": "text/html; charset=utf-8",
        "content-security-policy": content_security_policy(page),
    }
    info = check_viewer_page("http://kinopt.test/v1/jobs/rope/view", traces, serve=(page, headers))
    assert info["sliders"] == 1 and info["frames"] >= 50


@pytest.mark.live
def test_the_viewer_policy_stops_an_injected_script_in_chromium() -> None:
    from playwright.sync_api import sync_playwright

    from kinopt.service.viewer import content_security_policy
    from tests.service.conftest import CHROMIUM, CHROMIUM_ARGS, require_chromium

    require_chromium()
    page, _ = _rope_page()
    csp = content_security_policy(page)
    # e.g. a scene name that escaped into the page: its script is not one of the page's own hashes
    tampered = page.replace("</body>", "<script>document.title = 'injected'</script></body>", 1)
    titles = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            for label, headers in (("with", {"content-security-policy": csp}), ("without", {})):
                tab = browser.new_page()
                url = f"http://kinopt.test/{label}"
                tab.route(url, _fulfil(tampered, headers))
                tab.goto(url, wait_until="load", timeout=60_000)
                titles[label] = tab.title()
        finally:
            browser.close()
    assert titles["without"] == "injected"  # the injection works on a page without the policy
    assert titles["with"] != "injected"


def _fulfil(body: str, headers: dict[str, str]) -> Any:
    def handle(route: Any) -> None:
        route.fulfill(status=200, body=body, headers={"content-type": "text/html", **headers})

    return handle
