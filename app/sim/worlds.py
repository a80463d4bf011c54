"""Opening a text world by dataset name: the synthetic houses, or R2R / REVERIE read from the data folder."""

from __future__ import annotations

from pathlib import Path

from app.sim.data import SPLIT_FILES, default_data_dir, require_data
from app.sim.world import NavigationWorld


def open_world(dataset: str, data_dir: Path | None = None, *, seed: int = 0) -> NavigationWorld:
    """SyntheticWorld(seed) for `synthetic:*`; else the R2R/REVERIE text world of `data_dir` (default
    SEVLN_DATA_DIR, else ./data), checked first so a missing or broken folder fails with DataDirError."""
    if dataset.startswith("synthetic"):
        from app.sim.synthetic import SyntheticWorld

        return SyntheticWorld(seed=seed)
    from app.sim.r2r import R2RTextWorld

    if dataset not in SPLIT_FILES:
        raise ValueError(
            f"unknown dataset {dataset!r}; known: synthetic:test, synthetic:train, {', '.join(SPLIT_FILES)}"
        )
    folder = data_dir or default_data_dir()
    require_data(folder, [dataset])
    return R2RTextWorld(folder)
