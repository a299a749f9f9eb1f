"""tune/html_report.py and python -m tune.report: a finished run on one self-contained page, parsed
back here (its sections, its tables' rows against the run's CSV files, its embedded images decoded)."""
import base64
import html.parser
import io
import pathlib
import shutil
import subprocess
import sys

import pandas as pd
from PIL import Image

from tune import html_report as HR
from tune import report as RE

RUN = pathlib.Path(__file__).resolve().parent.parent / "docs" / "tune_cpu_8gen"


class _Page(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.h2, self.images, self.rows, self.links, self._in_h2 = [], [], 0, [], False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self._in_h2 = tag == "h2"
        if tag == "img":
            self.images.append(a["src"])
        if tag == "tr":
            self.rows += 1
        if tag in ("link", "script") or (tag == "a" and a.get("href", "").startswith("http")):
            self.links.append(a)

    def handle_data(self, data):
        if self._in_h2:
            self.h2.append(data)
            self._in_h2 = False


def test_the_report_of_a_finished_run(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(RUN, run)
    path = HR.write(run)
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    for section in ("Evaluation: the tuned gains against the paper's", "Figures", "Search progress", "Best candidate",
                    "Per scenario", "Configuration", "Provenance"):
        assert section in page.h2, section
    assert not page.links  # self-contained: nothing fetched from elsewhere
    assert len(page.images) == 2  # paper_vs_tuned.png and loss_curves.png (the run's GIF is not kept in docs/)
    for src in page.images:
        head, data = src.split(",", 1)
        assert head == "data:image/png;base64"
        assert Image.open(io.BytesIO(base64.b64decode(data))).size[0] > 100
    ev, per = pd.read_csv(run / "evaluation.csv"), pd.read_csv(run / "evaluation_scenarios.csv")
    iterations = pd.read_parquet(run / "history.parquet")["iteration"].nunique()
    n_tuned = len(RE.load_best(run)["tuned"])
    # header + rows of: evaluation, progress, tuned parameters, per scenario, provenance (>= 2 rows)
    assert page.rows >= (1 + len(ev)) + (1 + iterations) + (1 + n_tuned) + (1 + len(per)) + 3
    progress = HR.progress(pd.read_parquet(run / "history.parquet"))
    assert list(progress["iteration"]) == list(range(iterations))
    assert progress["best so far"].is_monotonic_decreasing
    assert progress["best so far"].iloc[-1] == RE.load_best(run)["best"]["loss"]


def test_the_cli_writes_it_and_refuses_an_unfinished_run(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(RUN, run)
    r = subprocess.run([sys.executable, "-m", "tune.report", str(run)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (run / HR.REPORT).stat().st_size > 10_000
    (run / "best_params.json").unlink()
    r = subprocess.run([sys.executable, "-m", "tune.report", str(run)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "has no best_params.json: not a finished tuning run" in r.stderr
