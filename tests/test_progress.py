"""Stage progress: a bar on a terminal with log lines above it, whole log lines in a log file;
the end-of-run summary cuts long values between items, never inside one."""

import io
import logging
import sys

import pytest

from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (shared session fixture)
from pipelines.progress import Progress, eta_text
from pipelines.summary import format_value


def test_eta_estimates_the_time_left_from_the_rate_so_far():
    assert eta_text(10, 40, 5.0) == "10/40 (25%), 5.0 s, about 15.0 s left"
    assert eta_text(0, 40, 1.0) == "0/40 (0%), 1.0 s"            # no estimate before the first unit
    assert eta_text(40, 40, 300.0) == "40/40 (100%), 5.0 min"


def test_without_a_terminal_progress_is_whole_log_lines(caplog, capsys):
    caplog.set_level(logging.INFO, logger="fabric_jax.pipeline")
    with Progress(4, "stage: things", tty=False, log_every_s=0.0) as bar:
        bar.set_postfix_str("phase a")
        bar.update(1)
        bar.update(3)
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs[0] == "stage: things: started, 4 steps"
    assert msgs[1].startswith("stage: things: 1/4 (25%), ") and "left (phase a)" in msgs[1]
    assert msgs[-1].startswith("stage: things: done, 4/4 (100%)")
    assert len(msgs) == 3  # the last update is reported by the "done" line only
    err = capsys.readouterr().err
    assert "\r" not in err and "it/s" not in err  # no tqdm bar written


def test_on_a_terminal_log_lines_print_above_the_bar(monkeypatch):
    term = io.StringIO()
    monkeypatch.setattr(sys, "stderr", term)
    logger = logging.getLogger()
    handler = logging.StreamHandler(sys.stderr)  # like Hydra's console handler
    logger.addHandler(handler)
    try:
        with Progress(3, "stage: bar", tty=True) as bar:
            logging.getLogger("fabric_jax.pipeline").warning("a whole log line")
            bar.update(3)
    finally:
        logger.removeHandler(handler)
    out = term.getvalue()
    assert "stage: bar" in out  # the tqdm bar went to stderr
    lines = out.replace("\r", "\n").split("\n")
    assert "a whole log line" in lines  # on a line of its own, not glued to the bar


def test_disabled_progress_writes_nothing(caplog, capsys):
    caplog.set_level(logging.INFO)
    with Progress(2, "quiet", enabled=False) as bar:
        bar.update(2)
    assert not caplog.records and not capsys.readouterr().err
    with pytest.raises(ValueError, match="total -1"):
        Progress(-1, "bad")


def test_summary_cuts_long_values_between_items():
    d = {f"type-{i:02d}/a-long-name": f"policy{i}" for i in range(16)}
    text = format_value(d, width=100)
    assert len(text) <= 100 + len(", ... +16 more")
    shown = text.strip("{}").split(", ... +")[0].split(", ")
    assert all(item in {f"{k}: {v}" for k, v in d.items()} for item in shown)  # every shown item whole
    assert text.endswith(f"+{16 - len(shown)} more}}")
    assert format_value([0.123456, 2.0, True]) == "[0.1235, 2, true]"
    assert format_value(list(range(3))) == "[0, 1, 2]"


def test_report_stage_advances_its_bar_per_figure(tiny_run, tmp_path, caplog):  # noqa: F811
    """write_report drives the report stage's progress: drawing, one step per PNG, then the HTML."""
    from fabric_jax.analysis import load_run
    from pipelines.report import write_report

    caplog.set_level(logging.INFO, logger="fabric_jax.pipeline")
    bar = Progress(2, "report: figures and HTML", tty=False, log_every_s=0.0)
    with bar:
        res = write_report(load_run(tiny_run), tmp_path, progress=bar)
    assert bar.total == bar.n == res["figures"] + 2
    msgs = [r.getMessage() for r in caplog.records if r.getMessage().startswith("report: figures and HTML")]
    assert msgs[-1].startswith(f"report: figures and HTML: done, {res['figures'] + 2}/{res['figures'] + 2} (100%)")
    assert any(".png)" in m for m in msgs)  # the figure being written is named


def test_run_summary_prints_each_stages_recorded_seconds_and_the_total(tmp_path, capsys):
    import json

    from pipelines.engine import STAGE_RECORD
    from pipelines.summary import print_summary

    for name, secs, cpu in (("humans", 1.25, None), ("library", 10.5, 19.25)):
        (tmp_path / name).mkdir()
        rec = {"complete": True, "seconds": secs, "summary": {"n": 3}}
        if cpu is not None:
            rec["cpu_seconds"] = cpu
        (tmp_path / name / STAGE_RECORD).write_text(json.dumps(rec))
    print_summary(tmp_path, ["humans", "library", "report"])
    out = capsys.readouterr().out.splitlines()
    line = {ln.split()[0]: ln for ln in out[1:]}
    assert "1.2 s" in line["humans"] and "n=3" in line["humans"] and "cpu" not in line["humans"]  # an older record
    assert "10.5 s" in line["library"] and "cpu   19.2 s" in line["library"]
    assert " - " in line["report"]  # no record: no time
    assert "11.8 s" in line["total"] and "cpu   19.2 s" in line["total"]
