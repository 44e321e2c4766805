"""Drawing a report's figures side by side (analysis.figures.render)."""

from __future__ import annotations

import hashlib

import pytest

from analysis import figures
from subjects.workers import START_METHOD_ENV


def _bars(heights):
    fig, ax = figures.plt.subplots(figsize=(3, 2))
    ax.bar(range(len(heights)), heights)
    return fig


def _nothing():
    return None


def _broken():
    raise ZeroDivisionError("figure bug")


JOBS = [figures.FigureJob(f"bars{i}", _bars, ([1, i, 3],), svg=(i == 0)) for i in range(4)] + [figures.FigureJob("empty", _nothing)]


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("start", ["", "spawn"])
def test_the_same_files_in_order_whether_drawn_in_workers_or_here(tmp_path, monkeypatch, start):
    # "": forked workers where subjects.workers allows it; "spawn": every figure drawn here.
    monkeypatch.setenv(START_METHOD_ENV, start)
    got = figures.render(JOBS, tmp_path / "a")
    assert got == [["bars0.png", "bars0.svg"], ["bars1.png"], ["bars2.png"], ["bars3.png"], None]
    one = figures.render(JOBS, tmp_path / "b", workers=1)
    assert got == one
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")


def test_an_error_in_a_figure_is_raised(tmp_path):
    with pytest.raises(ZeroDivisionError, match="figure bug"):
        figures.render([*JOBS[:2], figures.FigureJob("broken", _broken)], tmp_path)
