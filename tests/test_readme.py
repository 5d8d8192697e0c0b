"""The README's library example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_starts_with_the_two_commands() -> None:
    lines = README.read_text().splitlines()
    assert lines[0].strip() == "pip install . && seqlap plan --summary -"
    assert lines[1].strip() == 'pip install ".[test]" && pytest -q'


def test_library_example_runs(capsys) -> None:
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    assert namespace["plan"].status == "optimal"
    assert len(namespace["published"]) == 1
    # the example's local patch was replanned by a window, as the README says
    window = namespace["planner"].last.stats["window"]
    assert window["auto"] and "full_lap" not in window
    out = capsys.readouterr().out
    assert "from update to plan" in out


def test_cold_check_example_runs() -> None:
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 2, "README has no cold-check example"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    before = namespace["planner"].last
    exec(compile(blocks[1], str(README), "exec"), namespace)
    planner, check = namespace["planner"], namespace["check"]
    assert check.status == "optimal"
    if check.lap_time_s < before.lap_time_s:
        assert planner.last is check
    else:
        assert planner.last is before
    # either way the plan's friction is known: a window for the next local update
    track = namespace["track"]
    k = 2 * track.n_points // 3
    patch = namespace["CirclePatch"](float(track.x_m[k]), float(track.y_m[k]), 20.0, mu=0.7)
    again = planner.replan([patch], window="auto")
    assert again.status == "optimal" and "length_m" in again.stats["window"]
