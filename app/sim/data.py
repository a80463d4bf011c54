"""The R2R / REVERIE / Matterport3D data folder: its default location, a check of what app.sim.r2r reads from it
(each problem said in one sentence with its fix), and `sevln data check`.

Layout (docs/data.md has the formats and sources): `connectivity/<scan>_connectivity.json` and `connectivity/scans.txt`;
`r2r/R2R_{train,val_seen,val_unseen,test}.json` and `r2r/MapGPT_72_scenes_processed.json`;
`reverie/REVERIE_{val_seen,val_unseen}.json` and `reverie/BBoxes.json`; per scan under `navgpt_observations/`:
`observations_list/`, `observations_list_summarized/` and `objects_list/<scan>.json`,
`observations_summarized/<scan>_summarized.json` and `navigable/<scan>_navigable.json`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

DATA_DIR_ENV = "SEVLN_DATA_DIR"
TOP_FOLDERS = ("connectivity", "r2r", "reverie", "navgpt_observations")
SCANS_TXT = "connectivity/scans.txt"
BBOXES = "reverie/BBoxes.json"
# Every split the text world reads, with its file and the fields each of its items must carry.
SPLIT_FILES: dict[str, str] = {
    "r2r:train": "r2r/R2R_train.json",
    "r2r:val_seen": "r2r/R2R_val_seen.json",
    "r2r:val_unseen": "r2r/R2R_val_unseen.json",
    "r2r:test": "r2r/R2R_test.json",
    "mapgpt72": "r2r/MapGPT_72_scenes_processed.json",
    "reverie:val_seen": "reverie/REVERIE_val_seen.json",
    "reverie:val_unseen": "reverie/REVERIE_val_unseen.json",
}
_R2R_FIELDS = ("scan", "path", "heading", "path_id", "instructions")
_SPLIT_FIELDS: dict[str, tuple[str, ...]] = {
    "r2r": _R2R_FIELDS,
    "mapgpt72": ("scan", "path", "heading", "path_id", "instr_id", "instruction"),
    "reverie": (*_R2R_FIELDS, "id", "objId"),
}
FOLDER_FIX = (
    "pass --data-dir /path/to/data or set SEVLN_DATA_DIR to the folder that holds connectivity/, r2r/, "
    "reverie/ and navgpt_observations/ (docs/data.md describes it and where to get it)."
)


def default_data_dir() -> Path:
    """SEVLN_DATA_DIR, else ./data relative to the working directory."""
    return Path(os.environ.get(DATA_DIR_ENV) or "data")


def scan_files(scan: str) -> tuple[str, ...]:
    """The files one scan needs, relative to the data folder: its graph, then its NavGPT perception."""
    obs = "navgpt_observations"
    return (
        f"connectivity/{scan}_connectivity.json",
        f"{obs}/observations_list/{scan}.json",
        f"{obs}/observations_list_summarized/{scan}.json",
        f"{obs}/objects_list/{scan}.json",
        f"{obs}/observations_summarized/{scan}_summarized.json",
        f"{obs}/navigable/{scan}_navigable.json",
    )


@dataclass(frozen=True)
class DataProblem:
    """One thing wrong with the data folder: the path concerned (relative to it), what is wrong, and the fix."""

    path: str
    problem: str
    fix: str

    def __str__(self) -> str:
        return f"{self.problem} Fix: {self.fix}"


def render_problems(folder: Path, problems: Sequence[DataProblem]) -> str:
    """The report `sevln data check` prints and every command that needs the data fails with."""
    count = f"{len(problems)} problem{'s' if len(problems) != 1 else ''}"
    lines = [f"the data folder {folder} has {count}:"]
    for p in problems:
        lines += [f"- {p.problem}", f"  fix: {p.fix}"]
    return "\n".join(lines)


class DataDirError(ValueError):
    """The data folder cannot serve what was asked; the message lists every problem with its fix."""

    def __init__(self, folder: Path, problems: Sequence[DataProblem]) -> None:
        self.folder = folder
        self.problems = list(problems)
        super().__init__(render_problems(folder, self.problems))


def _copy_fix(rel: str) -> str:
    return f"copy {rel} again from a complete data folder (docs/data.md says where each file comes from)."


class _Checker:
    """Collects the problems of one folder; `quick` checks presence only for per-scan files (no parsing)."""

    def __init__(self, folder: Path, *, quick: bool) -> None:
        self.folder = folder
        self.quick = quick
        self.problems: list[DataProblem] = []

    def add(self, path: str, problem: str, fix: str) -> None:
        self.problems.append(DataProblem(path, problem, fix))

    def present(self, rel: str, why: str = "") -> bool:
        if (self.folder / rel).is_file():
            return True
        self.add(rel, f"{rel} is missing{why}.", _copy_fix(rel))
        return False

    def load(self, rel: str, why: str = "") -> tuple[bool, Any]:
        """(parsed, value) of a JSON file, reporting a missing or unparsable one."""
        if not self.present(rel, why):
            return False, None
        try:
            with (self.folder / rel).open(encoding="utf-8") as fh:
                return True, json.load(fh)
        except json.JSONDecodeError as exc:
            self.add(rel, f"{rel} is not valid JSON ({exc}): it is truncated or corrupt.", _copy_fix(rel))
        except (OSError, UnicodeDecodeError) as exc:
            self.add(rel, f"{rel} cannot be read ({type(exc).__name__}: {exc}).", _copy_fix(rel))
        return False, None

    def shape(self, rel: str, value: Any, kind: type, what: str) -> bool:
        if isinstance(value, kind):
            return True
        self.add(rel, f"{rel} should hold {what}, but holds a {type(value).__name__}.", _copy_fix(rel))
        return False

    # -- the parts ------------------------------------------------------------------------------------------
    def scans_listed(self) -> list[str] | None:
        """The scan ids of connectivity/scans.txt (None when it is missing)."""
        path = self.folder / SCANS_TXT
        if not path.is_file():
            self.add(
                SCANS_TXT,
                f"{SCANS_TXT} is missing.",
                "write it with one scan id per line (the <scan> of every connectivity/<scan>_connectivity.json), "
                f"or {_copy_fix(SCANS_TXT)}",
            )
            return None
        scans = [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
        if not scans:
            self.add(SCANS_TXT, f"{SCANS_TXT} lists no scans.", _copy_fix(SCANS_TXT))
        return scans

    def split(self, name: str) -> list[str]:
        """Check one split file; returns the scans its items name, in first-seen order."""
        rel = SPLIT_FILES[name]
        ok, items = self.load(rel)
        fields = _SPLIT_FIELDS[name.partition(":")[0]]
        what = f"a list of episodes, each with {', '.join(fields)}"
        if not ok or not self.shape(rel, items, list, what):
            return []
        if not items:
            self.add(rel, f"{rel} holds no episodes.", _copy_fix(rel))
        for i, item in enumerate(items):
            lacking = [f for f in fields if f not in item] if isinstance(item, dict) else list(fields)
            if lacking:
                self.add(
                    rel,
                    f"{rel} should hold {what}, but item {i} lacks {', '.join(lacking)}.",
                    _copy_fix(rel),
                )
                return []
        return list(dict.fromkeys(str(item["scan"]) for item in items))

    def scan(self, scan: str, why: str) -> None:
        """One scan's graph and perception files: present, and unless quick, parsed with the expected shape."""
        for rel in scan_files(scan):
            if self.quick:
                self.present(rel, why)
                continue
            ok, value = self.load(rel, why)
            if not ok:
                continue
            if rel.startswith("connectivity/"):
                what = "a list of viewpoints, each with image_id, pose, included and unobstructed"
                if self.shape(rel, value, list, what) and not all(
                    isinstance(v, dict) and {"image_id", "pose", "included", "unobstructed"} <= v.keys()
                    for v in value
                ):
                    self.add(rel, f"{rel} should hold {what}, but some entries lack them.", _copy_fix(rel))
            else:
                self.shape(rel, value, dict, "an object keyed by viewpoint id")

    def bboxes(self) -> None:
        if self.quick:
            self.present(BBOXES)
            return
        ok, value = self.load(BBOXES)
        if ok:
            self.shape(BBOXES, value, dict, 'an object keyed by "<scan>_<viewpoint>"')


def check_data_dir(
    path: Path, *, splits: Iterable[str] | None = None, quick: bool = False
) -> list[DataProblem]:
    """Every problem of a data folder, in a stable order (empty when it is fine).

    `splits` limits the check to what those splits need (their files, the scans they name and those scans'
    files); by default every split is checked, and every scan of connectivity/scans.txt. `quick` checks the
    per-scan files for presence only (a few milliseconds) instead of parsing them (about a second on the full
    87 MB folder).
    """
    folder = Path(path)
    if not folder.exists():
        return [DataProblem(".", f"the data folder {folder} does not exist.", FOLDER_FIX)]
    if not folder.is_dir():
        return [DataProblem(".", f"the data folder {folder} is not a folder.", FOLDER_FIX)]
    if not any((folder / top).is_dir() for top in TOP_FOLDERS):
        return [
            DataProblem(
                ".",
                f"{folder} holds none of {', '.join(t + '/' for t in TOP_FOLDERS)}, so it is not the data folder.",
                FOLDER_FIX,
            )
        ]
    wanted = list(SPLIT_FILES) if splits is None else [s for s in splits if s in SPLIT_FILES]
    needed = {"connectivity", "navgpt_observations"} | {SPLIT_FILES[s].partition("/")[0] for s in wanted}
    check = _Checker(folder, quick=quick)
    missing = [top for top in TOP_FOLDERS if top in needed and not (folder / top).is_dir()]
    for top in missing:
        check.add(f"{top}/", f"{folder} has no {top}/ folder.", _copy_fix(f"{top}/"))
    if "connectivity" in missing or "navgpt_observations" in missing:
        return check.problems
    listed = check.scans_listed()
    named: dict[str, str] = {}  # scan -> the first split file naming it
    for name in wanted:
        if SPLIT_FILES[name].partition("/")[0] in missing:
            continue
        for scan in check.split(name):
            named.setdefault(scan, SPLIT_FILES[name])
    if "reverie" not in missing and any(name.startswith("reverie:") for name in wanted):
        check.bboxes()
    if listed is not None:
        known = set(listed)
        for scan, rel in named.items():
            if scan not in known:
                check.add(
                    SCANS_TXT,
                    f"scan {scan} is named by {rel} but {SCANS_TXT} does not list it.",
                    f"add {scan} to {SCANS_TXT} and copy its connectivity and navgpt_observations files.",
                )
    scans = dict(named)
    if splits is None:
        for scan in listed or []:
            scans.setdefault(scan, SCANS_TXT)
    for scan, rel in sorted(scans.items()):
        check.scan(scan, f" (scan {scan}, named by {rel})")
    return check.problems


def require_data(path: Path, splits: Iterable[str]) -> None:
    """Raise DataDirError when the folder cannot serve these splits (a quick check: presence and splits)."""
    problems = check_data_dir(path, splits=splits, quick=True)
    if problems:
        raise DataDirError(Path(path), problems)


@contextmanager
def exit_on_data_problems() -> Iterator[None]:
    """For commands: a DataDirError inside becomes its message on stderr and exit code 2, not a traceback."""
    try:
        yield
    except DataDirError as err:
        typer.echo(str(err), err=True)
        raise typer.Exit(code=2) from None


data_app = typer.Typer(help="The R2R / REVERIE / Matterport3D data folder.", no_args_is_help=True)


@data_app.callback()
def data_callback() -> None:
    """The R2R / REVERIE / Matterport3D data folder (default SEVLN_DATA_DIR, else ./data)."""


@data_app.command("check")
def check_command(
    data_dir: Annotated[
        Path | None, typer.Option(help="the data folder (default SEVLN_DATA_DIR, else ./data)")
    ] = None,
    quick: Annotated[
        bool,
        typer.Option(help="per-scan files: presence only, no parsing (milliseconds instead of a second)"),
    ] = False,
) -> None:
    """Check the data folder: prints OK, or each problem with its fix and exits 1."""
    folder = data_dir or default_data_dir()
    problems = check_data_dir(folder, quick=quick)
    if problems:
        typer.echo(render_problems(folder, problems), err=True)
        raise typer.Exit(code=1)
    scans = (folder / SCANS_TXT).read_text(encoding="utf-8").split()
    how = "present" if quick else "present and parsed"
    typer.echo(f"OK: {folder}: {len(SPLIT_FILES)} splits and {len(scans)} scans, every file {how}")
