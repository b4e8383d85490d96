"""Campaigns flown in chunks (arena.campaign.streaming): the same bytes as one batch whatever the
chunk size and the number of processes, no batch larger than the chunk, a progress line with an
ETA that --quiet silences, one-line errors for bad options; and the figure process."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from arena import cli
from arena.campaign import fig5, figure_process, metrics, runner, spec, streaming

ROOT = Path(__file__).resolve().parents[1]

# three cases of three trials (3 s each), with their ideal twins: 18 trials
CAMPAIGN = """
name = "chunks"
seed = 5
trials = 3
duration = 3.0
ideal_too = true
[vehicle]
gyro_bias_sigma = 0.005
thrust_factor_sigma = 0.01
rotor_drag = 0.4467
hub_height = 0.05
gyro_noise = 0.00087
mocap_pos_noise = 0.0001
[[case]]
name = "hover"
initial_speed = 0.0
fault = { kind = "mocap_outage" }
[[case]]
name = "2 m/s"
initial_speed = 2.0
fault = { kind = "mocap_outage" }
[[case]]
name = "command blip"
initial_speed = 1.0
fault = { kind = "command_loss", trigger = "time", at = 0.6, duration = 0.3 }
"""
RESULTS = ("trials.csv", "summary.json", "comparison.md")


def _run(args: list[str]) -> int:
    return cli.main(["campaign", "run", *args])


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> tuple[Path, Path]:
    """(campaign file, outputs of one batch)."""
    d = tmp_path_factory.mktemp("whole")
    f = d / "chunks.toml"
    f.write_text(CAMPAIGN)
    assert _run([str(f), "--out", str(d / "out"), "--quiet"]) == 0
    return f, d / "out"


@pytest.mark.parametrize("chunk, jobs", [(1, 1), (4, 1), (5, 2)])
def test_chunks_give_the_bytes_of_one_batch(whole, tmp_path, chunk, jobs):
    f, ref = whole
    out = tmp_path / "out"
    assert (
        _run([str(f), "--out", str(out), "--quiet", "--chunk", str(chunk), "--jobs", str(jobs)])
        == 0
    )
    for name in RESULTS:
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    assert (out / "fig5.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == sorted((*RESULTS, "fig5.png"))


def test_no_batch_is_larger_than_the_chunk(whole, tmp_path, monkeypatch):
    f, ref = whole
    c = spec.load(f)
    sizes: list[int] = []
    real = runner.build

    def build(c, ideal_too=False, trials=None):
        b, t = real(c, ideal_too, trials)
        sizes.append(b.m)
        return b, t

    monkeypatch.setattr(runner, "build", build)
    s = streaming.run(c, True, tmp_path / "trials.csv", chunk=4, jobs=1)
    n = runner.count(c, True)
    assert n == 18 and s.trials == n and s.chunks == 5 and s.largest_chunk == 4
    flown, again = sizes[:-1], sizes[-1]  # the last batch: the typical trials, flown again
    assert flown == [4, 4, 4, 4, 2] and again == len(c.case)
    assert (tmp_path / "trials.csv").read_bytes() == (ref / "trials.csv").read_bytes()


def test_progress_line_with_an_eta_and_quiet_silences_it(whole, tmp_path, capsys):
    f, _ = whole
    assert _run([str(f), "--out", str(tmp_path / "a"), "--chunk", "6", "--jobs", "1"]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "ETA" in ln]
    assert lines, err
    assert lines[-1].startswith("chunks: 18/18 trials (100 %)") and "ETA 0:00" in lines[-1]
    assert _run([str(f), "--out", str(tmp_path / "b"), "--chunk", "6", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""


def test_progress_line_eta():
    import io

    buf = io.StringIO()
    line = streaming.ProgressLine("x", stream=buf)
    line.t0 -= 10.0  # 10 s in
    line(25, 100)
    assert buf.getvalue() == "x: 25/100 trials (25 %), 0:10 elapsed, ETA 0:30\n"


@pytest.mark.parametrize(
    "extra, needle", [(["--chunk", "0"], "--chunk 0"), (["--jobs", "0"], "--jobs 0")]
)
def test_bad_chunk_options_fail_with_one_line(whole, tmp_path, capsys, extra, needle):
    f, _ = whole
    assert _run([str(f), "--out", str(tmp_path / "o"), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "o").exists()
    assert figure_process._spare is None  # the prestarted figure process is gone


def test_tally_picks_the_typical_trial_as_the_figure_does(whole):
    f, _ = whole
    c = spec.load(f)
    r = runner.run(c)
    rows = metrics.trial_rows(r)
    tally = metrics.Tally()
    for row, t in zip(rows, r.trials, strict=True):
        tally.add(t.case_index, row)
    for ci in range(len(c.case)):
        idx = [i for i, t in enumerate(r.trials) if t.case_index == ci and t.variant == "model"]
        assert r.trials[fig5._typical(rows, idx)].trial == tally.typical(ci, "paper")


def test_figure_process_draws_what_this_process_draws(whole, tmp_path):
    f, _ = whole
    c = spec.load(f)
    r = runner.run(c)
    rows = metrics.trial_rows(r)
    ((name, pic),) = fig5.pictures(r, rows)
    fig5.write(tmp_path / "here.png", r, rows)
    fp = figure_process.FigureProcess()
    fp.layout([len(c.case)])
    fp.draw([(tmp_path / "there.png", pic)])
    fp.finish()
    assert (tmp_path / "there.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_a_failing_figure_process_names_its_error(tmp_path):
    fp = figure_process.FigureProcess()
    fp.draw([(tmp_path / "x.png", "not a picture")])
    with pytest.raises(figure_process.FigureError, match="AttributeError"):
        fp.finish()
    assert not (tmp_path / "x.png").exists()


def test_figure_process_without_a_request_exits_quietly():
    p = subprocess.run(
        [sys.executable, "-m", "arena.campaign.figure_process", "0", "1"],
        input=pickle.dumps(("layout", [2])),
        capture_output=True,
        cwd=ROOT,
        timeout=60,
    )
    assert p.returncode == 0 and p.stderr == b""


def test_spans_cover_every_trial_once():
    assert streaming.spans(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert streaming.spans(3, 10) == [(0, 3)]
    c = spec.decode(CAMPAIGN)
    every = runner.trials_of(c, True)
    pieces = [t for a, b in streaming.spans(len(every), 4) for t in runner.trials_of(c, True, a, b)]
    assert pieces == every
    assert np.all(np.diff([t.index for t in pieces]) == 1)
