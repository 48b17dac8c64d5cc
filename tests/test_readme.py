"""README's Python API block runs as printed (it went stale once, silently: the feed-forward
law's scenario coordinates grew a rate and the example kept two values)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = "# the whole pipeline"


def _api_block() -> str:
    text = (ROOT / "README.md").read_text()
    block = text.split("## Python API", 1)[1].split("```python\n", 1)[1]
    return block.split("\n```", 1)[0]


def test_readme_python_api_block_runs():
    code = _api_block()
    assert PIPELINE in code
    stages, pipeline = code.split(PIPELINE, 1)
    pipeline = pipeline.split("\n", 1)[1]                  # the rest of the comment line
    ns: dict = {}
    exec(compile(stages, "README.md", "exec"), ns)          # the stages, as printed
    assert ns["design"].verdict == "feasible" and ns["gain"].alpha > 0
    assert ns["res"].metrics["observer"][0].mae < 5e-3      # m: the run converged
    # the pipeline part (a full default design, ~30 s, what tests/test_design covers): its
    # calls must exist with the keywords the README passes
    tree = ast.parse(pipeline)
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
             and isinstance(n.func, ast.Attribute) and isinstance(n.func.value, ast.Name)
             and n.func.value.id == "pipeline"]
    assert {c.func.attr for c in calls} == {"run_design", "load_config"}
    import inspect
    for c in calls:
        params = inspect.signature(getattr(ns["pipeline"], c.func.attr)).parameters
        assert {k.arg for k in c.keywords} <= set(params), c.func.attr
