"""Run-folder file handling: atomic writes and reads that never see half a file."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from safeoc.io import atomic_write, read_parquet


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path: Path) -> None:
    target = tmp_path / "result.txt"
    target.write_text("old")

    def fail(tmp: Path) -> None:
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(target, fail)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["result.txt"]


def test_read_parquet_sees_whole_versions_while_another_thread_rewrites(tmp_path: Path) -> None:
    """Each version v has a different length and holds only v, so a mixed read shows itself."""
    target = tmp_path / "metrics.parquet"

    def version(v: int) -> pd.DataFrame:
        return pd.DataFrame({"v": np.full(1 + 37 * (v % 50), v, dtype=np.int64)})

    atomic_write(target, lambda tmp: version(0).to_parquet(tmp, index=False))
    stop = threading.Event()

    def rewrite() -> None:
        v = 1
        while not stop.is_set():
            atomic_write(target, lambda tmp, v=v: version(v).to_parquet(tmp, index=False))
            v += 1

    writer = threading.Thread(target=rewrite)
    writer.start()
    try:
        for _ in range(300):
            frame = read_parquet(target)
            v = int(frame["v"].iloc[0])
            assert frame.equals(version(v))
    finally:
        stop.set()
        writer.join()


def test_a_result_file_names_its_run_by_the_run_folders_name(tmp_path: Path) -> None:
    from safeoc.io import check_same_run, recorded_run

    file = tmp_path / "result.json"
    for data, name in (
        ({"run": "/old/place/runs/env=Hopper_seed=0_ab12"}, "env=Hopper_seed=0_ab12"),
        ({"run": "runs/mine/"}, "mine"),
        ({"run": "."}, None),  # names no folder: taken as no record
        ({"method": "exact"}, None),  # an older file
        ([1, 2], None),
    ):
        file.write_text(json.dumps(data))
        assert recorded_run(file) == name, data
    file.write_text("{not json")
    assert recorded_run(file) is None and recorded_run(tmp_path / "none.json") is None
    file.write_text(json.dumps({"run": "/elsewhere/mine"}))
    check_same_run(tmp_path, "result.json", tmp_path / "mine", "an evaluation")  # moved: same
    with pytest.raises(ValueError, match="holds an evaluation of run 'mine', not of"):
        check_same_run(tmp_path, "result.json", tmp_path / "other", "an evaluation")
