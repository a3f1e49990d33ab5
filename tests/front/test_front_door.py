"""The front door (``kinopt``): its exports, its lightness, the request format round trip, and one package."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import kinopt
from kinopt.planning.format import PlanRequestModel, load_request, request_model, to_problem
from tests.conftest import LAB_JSON, ROOT, lab_request

LAYERS = ("core", "ocp", "planning", "service")


def test_all_lists_exactly_the_exports_and_each_resolves() -> None:
    assert set(kinopt.__all__) == {"__version__", *kinopt._EXPORTS}
    for name in kinopt.__all__:
        assert getattr(kinopt, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = kinopt.nope  # type: ignore[attr-defined]


def _loaded_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd="/")
    return set(out.stdout.split())


@pytest.mark.parametrize(
    "statement", ["import kinopt", "import kinopt.service.client", "import kinopt.planning.format"]
)
@pytest.mark.live
def test_light_imports_load_no_solver_collision_or_scipy(statement: str) -> None:
    loaded = _loaded_after(statement)
    heavy = {"casadi", "fcl", "scipy", "fastapi", "uvicorn", "trimesh", "octomap"} & loaded
    assert not heavy, f"{statement} loads {sorted(heavy)}"
    if "client" in statement:
        assert "sqlite3" not in loaded


@pytest.mark.live
def test_the_layer_folders_are_not_top_level_packages() -> None:
    for layer in LAYERS:
        r = subprocess.run([sys.executable, "-c", f"import {layer}"], capture_output=True, text=True, cwd="/")
        assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr, layer


def test_no_file_imports_a_layer_by_its_bare_name() -> None:
    offenders = []
    for path in ROOT.rglob("*.py"):
        if any(part in (".venv", "build") or part.startswith(".") for part in path.relative_to(ROOT).parts):
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in LAYERS]
    assert not offenders, offenders


def test_request_round_trip_through_the_core_types() -> None:
    problem, options = load_request(LAB_JSON)
    model = request_model(problem, options)
    assert to_problem(model) == (problem, options)
    assert model == PlanRequestModel.model_validate(lab_request())


def test_load_request_names_the_field_and_the_file(tmp_path: Path) -> None:
    bad = lab_request()
    bad["start"]["position"] = [1.0, 2.0]
    with pytest.raises(kinopt.InvalidRequestError) as exc:
        kinopt.load_request(bad)
    assert exc.value.field is not None and exc.value.field.startswith("start.position")
    missing = tmp_path / "nope.json"
    with pytest.raises(kinopt.InvalidRequestError) as exc:
        kinopt.load_request(missing)
    assert exc.value.field == "file"


@pytest.mark.slow
def test_plan_from_a_request_file_is_optimal_and_dumps_as_the_http_answer() -> None:
    result = kinopt.plan(LAB_JSON)
    assert result.status is kinopt.PlanStatus.OPTIMAL
    assert result.certificate is not None and result.certificate.passed
    answer = kinopt.dump_result(result)
    assert json.loads(json.dumps(answer))["status"] == "optimal"
    assert answer["duration_s"] == pytest.approx(result.duration_s)


def test_every_package_folder_is_listed_for_the_wheel() -> None:
    import tomllib

    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {name: Path(path) for name, path in setup["package-dir"].items()}
    found = set()
    for name, folder in folders.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    assert set(setup["packages"]) == found
