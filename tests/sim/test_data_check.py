"""`sevln data check` and the data folder's default: the real folder passes, a deliberately broken copy is
described problem by problem, and the commands that need data fail with the same sentences."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from app.cli import cli
from app.sim.data import (
    FOLDER_FIX,
    DataDirError,
    DataProblem,
    check_data_dir,
    default_data_dir,
    require_data,
    scan_files,
)


def test_default_data_dir_is_the_setting_else_data_in_the_working_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("SEVLN_DATA_DIR", raising=False)
    assert default_data_dir() == Path("data")
    monkeypatch.setenv("SEVLN_DATA_DIR", str(tmp_path))
    assert default_data_dir() == tmp_path


def test_the_real_data_folder_passes(data_dir: Path) -> None:
    assert check_data_dir(data_dir) == []
    assert check_data_dir(data_dir, quick=True) == []
    result = CliRunner().invoke(cli, ["data", "check", "--data-dir", str(data_dir)])
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"OK: {data_dir}: 7 splits and 90 scans")


@pytest.fixture
def broken(data_dir: Path, tmp_path: Path) -> tuple[Path, str, str, str]:
    """A copy holding two val_unseen scans: scan B lacks its objects_list file, scan A's navigable file holds a
    list, R2R_val_seen.json is truncated, the other splits and reverie/ are absent. Returns (folder, A, B,
    the truncated file's JSON error)."""
    folder = tmp_path / "data"
    items = json.loads((data_dir / "r2r" / "R2R_val_unseen.json").read_text())
    a, b = sorted(dict.fromkeys(item["scan"] for item in items))[:2]
    (folder / "connectivity").mkdir(parents=True)
    (folder / "connectivity" / "scans.txt").write_text(f"{a}\n{b}\n")
    for scan in (a, b):
        for rel in scan_files(scan):
            (folder / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(data_dir / rel, folder / rel)
    (folder / f"navgpt_observations/objects_list/{b}.json").unlink()
    (folder / f"navgpt_observations/navigable/{a}_navigable.json").write_text("[]")
    (folder / "r2r").mkdir()
    kept = [item for item in items if item["scan"] in (a, b)]
    (folder / "r2r" / "R2R_val_unseen.json").write_text(json.dumps(kept))
    truncated = (data_dir / "r2r" / "R2R_val_seen.json").read_text()[:2000]
    (folder / "r2r" / "R2R_val_seen.json").write_text(truncated)
    with pytest.raises(json.JSONDecodeError) as err:
        json.loads(truncated)
    return folder, a, b, str(err.value)


def _copy_fix(rel: str) -> str:
    return f"copy {rel} again from a complete data folder (docs/data.md says where each file comes from)."


def test_a_broken_copy_names_exactly_what_is_missing_or_malformed(broken: tuple[Path, str, str, str]) -> None:
    folder, a, b, json_error = broken
    seen = "r2r/R2R_val_seen.json"
    navigable = f"navgpt_observations/navigable/{a}_navigable.json"
    objects = f"navgpt_observations/objects_list/{b}.json"
    truncated = DataProblem(
        seen, f"{seen} is not valid JSON ({json_error}): it is truncated or corrupt.", _copy_fix(seen)
    )
    shape = DataProblem(
        navigable,
        f"{navigable} should hold an object keyed by viewpoint id, but holds a list.",
        _copy_fix(navigable),
    )
    gone = DataProblem(
        objects, f"{objects} is missing (scan {b}, named by r2r/R2R_val_unseen.json).", _copy_fix(objects)
    )

    splits = ["r2r:val_unseen", "r2r:val_seen"]
    assert check_data_dir(folder, splits=splits) == [truncated, shape, gone]
    assert check_data_dir(folder, splits=splits, quick=True) == [
        truncated,
        gone,
    ]  # quick does not parse scans
    assert check_data_dir(folder, splits=["r2r:val_unseen"], quick=True) == [gone]

    def missing(rel: str) -> DataProblem:
        return DataProblem(rel, f"{rel} is missing.", _copy_fix(rel))

    everything = check_data_dir(folder)
    assert everything == [
        DataProblem("reverie/", f"{folder} has no reverie/ folder.", _copy_fix("reverie/")),
        missing("r2r/R2R_train.json"),
        truncated,
        missing("r2r/R2R_test.json"),
        missing("r2r/MapGPT_72_scenes_processed.json"),
        shape,
        gone,
    ]
    result = CliRunner().invoke(cli, ["data", "check", "--data-dir", str(folder)])
    assert result.exit_code == 1
    assert f"the data folder {folder} has 7 problems:" in result.output
    for problem in everything:
        assert f"- {problem.problem}\n  fix: {problem.fix}" in result.output


def test_a_scan_named_by_a_split_must_be_listed(broken: tuple[Path, str, str, str]) -> None:
    folder, a, b, _ = broken
    (folder / "connectivity" / "scans.txt").write_text(f"{a}\n")
    problems = check_data_dir(folder, splits=["r2r:val_unseen"], quick=True)
    assert problems[0] == DataProblem(
        "connectivity/scans.txt",
        f"scan {b} is named by r2r/R2R_val_unseen.json but connectivity/scans.txt does not list it.",
        f"add {b} to connectivity/scans.txt and copy its connectivity and navgpt_observations files.",
    )


def test_a_missing_or_empty_folder_is_one_problem(tmp_path: Path) -> None:
    nowhere = tmp_path / "nowhere"
    assert check_data_dir(nowhere) == [
        DataProblem(".", f"the data folder {nowhere} does not exist.", FOLDER_FIX)
    ]
    with pytest.raises(DataDirError) as err:
        require_data(tmp_path, ["r2r:val_unseen"])
    assert [p.problem for p in err.value.problems] == [
        f"{tmp_path} holds none of connectivity/, r2r/, reverie/, navgpt_observations/, so it is not the data folder."
    ]


@pytest.mark.parametrize("command", ["run", "bench"])
def test_commands_that_need_the_data_fail_with_the_checks_sentence(command: str, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    args = [command, "--dataset", "r2r:val_unseen", "--data-dir", str(empty)]
    if command == "bench":
        args += ["--in-process", "--quiet", "--out", str(tmp_path / "out")]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 2, result.output
    (problem,) = check_data_dir(empty, splits=["r2r:val_unseen"], quick=True)
    assert f"- {problem.problem}\n  fix: {problem.fix}" in result.output
    assert "Traceback" not in result.output


def test_a_broken_folder_stops_sevln_run_with_its_problems(broken: tuple[Path, str, str, str]) -> None:
    folder, _a, _b, _ = broken
    result = CliRunner().invoke(cli, ["run", "--dataset", "r2r:val_unseen", "--data-dir", str(folder)])
    assert result.exit_code == 2, result.output
    for problem in check_data_dir(folder, splits=["r2r:val_unseen"], quick=True):
        assert problem.problem in result.output
