"""Training-curve plots: the line lands where a direct linear map of its data puts it, ticks
are round numbers that cover the data, metrics.jsonl is read as a resumed run means it, and
``hybrid-train plot`` writes the PNG."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from hybridpoint.io import InputError
from hybridpoint.plots import COLORS, MARGIN, line_plot, nice_ticks, read_metrics


def test_nice_ticks_are_round_and_cover_the_data():
    t = nice_ticks(0.013, 0.87)
    assert t[0] <= 0.013 and t[-1] >= 0.87
    steps = np.diff(t)
    assert np.allclose(steps, steps[0])
    mantissa = steps[0] / 10 ** np.floor(np.log10(steps[0]))
    assert any(np.isclose(mantissa, m) for m in (1, 2, 5))
    assert 3 <= len(t) <= 11
    assert np.allclose(nice_ticks(0, 100), [0, 20, 40, 60, 80, 100])
    assert len(nice_ticks(2.0, 2.0)) >= 2  # a constant series still gets an axis


def test_line_lands_on_its_data_coordinates():
    # y = 3 - x/50 on x in [10, 200]; the axes span the round ticks around the data
    x = np.linspace(10, 200, 40)
    y = 3 - x / 50
    w, h = 640, 300
    img, ax = line_plot({"run": (x, y)}, size=(w, h))
    assert img.shape == (h, w, 3) and img.dtype == np.uint8
    left, right, top, bottom = MARGIN
    assert (ax.x0, ax.y0, ax.x1, ax.y1) == (left, top, w - right, h - bottom)
    assert ax.xlim[0] <= 10 and ax.xlim[1] >= 200 and ax.ylim[0] <= y.min() and ax.ylim[1] >= y.max()
    # pixels of the line colour; for each column, the mean row against the linear map
    # computed here from the axes box and limits
    color = np.array(COLORS[0])
    mask = np.abs(img.astype(int) - color).sum(2) < 60
    cols = np.nonzero(mask.any(0))[0]
    px_lo = left + (10 - ax.xlim[0]) / (ax.xlim[1] - ax.xlim[0]) * (w - right - left)
    px_hi = left + (200 - ax.xlim[0]) / (ax.xlim[1] - ax.xlim[0]) * (w - right - left)
    assert abs(cols.min() - px_lo) <= 2 and abs(cols.max() - px_hi) <= 2
    for c in cols[5:-5:7]:
        xd = ax.xlim[0] + (c - left) / (w - right - left) * (ax.xlim[1] - ax.xlim[0])
        yd = 3 - xd / 50
        row = (h - bottom) - (yd - ax.ylim[0]) / (ax.ylim[1] - ax.ylim[0]) * (h - bottom - top)
        assert abs(np.nonzero(mask[:, c])[0].mean() - row) <= 1.5


def test_two_runs_get_two_colours_and_nothing_to_draw_is_an_error():
    x = np.arange(5)
    img, _ = line_plot({"a": (x, x * 1.0), "b": (x, 4.0 - x)})
    for c in COLORS[:2]:
        assert (np.abs(img.astype(int) - np.array(c)).sum(2) < 60).sum() > 20
    with pytest.raises(InputError):
        line_plot({"a": (np.array([]), np.array([]))})


def test_read_metrics_keeps_the_last_row_of_a_step(tmp_path):
    p = tmp_path / "metrics.jsonl"
    rows = [{"step": 10, "loss": 2.0}, {"step": 20, "loss": 1.5}, {"step": 20, "loss": 1.4}, {"step": 30, "loss": 1.0}]
    p.write_text("".join(json.dumps(r) + "\n" for r in rows) + "\n")
    got = read_metrics(tmp_path)
    assert [r["step"] for r in got] == [10, 20, 30] and got[1]["loss"] == 1.4
    p.write_text('{"step": 1, "loss": 1}\nnot json\n')
    with pytest.raises(InputError, match=r"metrics.jsonl:2"):
        read_metrics(p)
    with pytest.raises(InputError, match="no such metrics file"):
        read_metrics(tmp_path / "nothing")


def test_cli_plot_writes_one_panel_per_loss_column(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"step": s, "lr": 1e-4, "elapsed_s": s, "loss": 1 / s, "desc": 2 / s} for s in range(1, 11)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "loss.png"
    r = subprocess.run(
        [sys.executable, "-m", "hybridpoint.cli.train", "plot", str(run), "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img.shape == (2 * 240, 640, 3)  # loss and desc; lr and elapsed_s are bookkeeping
    r = subprocess.run(
        [sys.executable, "-m", "hybridpoint.cli.train", "plot", str(run), "--keys", "nope", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "nope" in r.stderr and "Traceback" not in r.stderr


def test_moving_average_matches_a_direct_window_mean():
    from hybridpoint.plots import moving_average

    y = np.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0])
    want = [np.mean(y[max(0, i - 2) : i + 1]) for i in range(len(y))]
    assert np.allclose(moving_average(y, 3), want)
    assert np.allclose(moving_average(y, 1), y)
