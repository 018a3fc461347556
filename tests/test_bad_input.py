"""Every case of nestrelay/bad_inputs.py through the real command line (``nestrelay.cli.main``, or the
HIL script's ``main``, in this process: a subprocess per case would add its imports' seconds to each):
exit status 2, exactly the case's one line on stderr, and no file or folder created or changed in the
case's folder. docs/bad_inputs.md is the generator's output."""

import importlib.util
import os
from pathlib import Path

import pytest

from nestrelay import bad_inputs
from nestrelay.bad_inputs import CASES, Workspace, argv, expected_line, matches

ROOT = Path(__file__).resolve().parents[1]


def _hil_script(name: str):
    """A script of hil_scripts/ (not a package) as a module."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "hil_scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_case(case, ws) -> int:
    """The case's command line through its program's ``main``; its exit status."""
    if case.script in ("capture_replay", "hil_run"):
        main = _hil_script(case.script).main
    elif case.script == "cgen":
        from emulator.can.cgen import main
    elif case.script == "nestrelay":
        from nestrelay.cli import main
    else:
        raise ValueError(f"unknown program {case.script!r}")
    return main(argv(case, ws))


def snapshot(folder: Path) -> dict:
    """Every folder under ``folder``, and every file with its size and modification time (a folder's
    own time changes with a staging folder made and removed in it)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in dirnames:
            out[str((Path(dirpath) / name).relative_to(folder))] = "folder"
        for name in filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(folder))] = (st.st_size, st.st_mtime_ns)
    return out


@pytest.mark.parametrize("case", CASES, ids=[f"{c.input}: {c.wrong}" for c in CASES])
def test_bad_input(case, random_export, tmp_path, monkeypatch, capsys):
    ws = Workspace(tmp_path, random_export)
    if case.setup is not None:
        case.setup(ws)
    before = snapshot(tmp_path)
    monkeypatch.chdir(tmp_path)       # a default output folder would land here too
    status = run_case(case, ws)
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and matches(case, ws, lines[0]), f"{lines}\nexpected {expected_line(case, ws)!r}"
    assert status == 2
    assert snapshot(tmp_path) == before


def test_the_good_policies_are_untouched(random_export):
    """The cases spoil copies: the shared export still loads."""
    from nestrelay.pipeline import int8_policies_for

    assert set(int8_policies_for(random_export)) == {"R1", "R2", "R3", "R4", "R5"}


def test_doc_is_the_generated_table():
    assert (ROOT / "docs" / "bad_inputs.md").read_text() == bad_inputs.markdown()
    assert bad_inputs.markdown().count("\n| ") == len(CASES) + 1


def test_cases_are_distinct():
    assert len({(c.input, c.wrong) for c in CASES}) == len(CASES)
