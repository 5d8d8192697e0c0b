"""CasADi's JIT files go to seqlap's temporary directory, not the working directory."""

from __future__ import annotations

import os

import casadi as ca
import pytest

from seqlap import jit
from seqlap.collocation import build_nlp
from seqlap.model import build_model
from seqlap.sqp.stage_eval import StageEvaluator
from seqlap.track import Track
from seqlap.vehicle import load_vehicle


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """A new temporary root (tmp_path/tmp) and a working directory (tmp_path/cwd)
    for the test, with no directory chosen yet."""
    root, cwd = tmp_path / "tmp", tmp_path / "cwd"
    root.mkdir()
    cwd.mkdir()
    monkeypatch.setattr(jit.tempfile, "gettempdir", lambda: str(root))
    monkeypatch.setattr(jit, "_DIRECTORY", None)
    monkeypatch.chdir(cwd)
    return root, cwd


def _compile(name: str) -> ca.Function:
    x = ca.SX.sym("x")
    f = ca.Function(name, [x], [ca.sin(x) * x], jit.jit_options())
    assert float(f(2.0)) == pytest.approx(2.0 * 0.9092974268256817)
    return f


def test_compiled_functions_leave_the_working_directory_alone(fresh):
    root, cwd = fresh
    f = _compile("f")
    # CasADi's own default put the C source, object and library into the working
    # directory for as long as the function lives
    assert os.listdir(cwd) == []
    used = jit.jit_directory()
    assert os.path.dirname(used) == str(root) and len(os.listdir(used)) >= 2
    if hasattr(os, "getuid"):
        assert os.path.basename(used) == f"seqlap-jit-{os.getuid()}"
        assert os.stat(used).st_mode & 0o077 == 0
    del f


def test_the_stage_functions_are_compiled_there(fresh):
    _, cwd = fresh
    track = Track.example(ds_m=40.0)
    nlp = build_nlp(track, build_model(load_vehicle("devbot"), "single_track"))
    StageEvaluator(nlp.stage, nlp.n_intervals, compiled=True)
    nlp.derivative_functions(compiled=True)
    assert os.listdir(cwd) == []
    assert len(os.listdir(jit.jit_directory())) >= 6


@pytest.mark.skipif(not hasattr(os, "getuid"), reason="no user ids on this system")
@pytest.mark.parametrize("squatted", ["file", "group-writable"])
def test_a_shared_path_that_is_not_ours_alone_gets_a_private_directory(fresh, squatted):
    root, _ = fresh
    shared = root / f"seqlap-jit-{os.getuid()}"
    if squatted == "file":
        shared.write_text("not a directory")
    else:
        shared.mkdir()
        shared.chmod(0o777)
    _compile("g")
    used = jit.jit_directory()
    assert used != str(shared) and os.path.dirname(used) == str(root)
    assert os.path.basename(used).startswith("seqlap-jit-")


def test_no_temporary_directory_is_a_runtime_error(fresh, monkeypatch):
    # the callers catch RuntimeError and interpret the functions instead
    def no_space(**_kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(jit, "_shared_directory", lambda: None)
    monkeypatch.setattr(jit.tempfile, "mkdtemp", no_space)
    with pytest.raises(RuntimeError, match=r"no temporary directory .*No space left"):
        jit.jit_options()
