"""``nbp report``: the HTML page of results folders, opened in a real (headless) browser."""

import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from nbp.cli import main

TINY = ["--sim-preset", "tiny", "--steps", "6", "--no-progress"]
BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def _browser() -> str | None:
    return next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)


def _browse(page: Path, profile: Path) -> tuple[str, list[str]]:
    """Open ``page`` (file://) in headless chromium; return the DOM after the load event (when the
    page's own check has run) and the console messages chromium logged (``CONSOLE`` lines of its
    log on stderr: uncaught errors and every console.* call; the page makes none of its own)."""
    cmd = [_browser(), "--headless=new", "--disable-gpu", "--no-sandbox", "--disable-dev-shm-usage",
           "--no-first-run", f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
           "--dump-dom", page.resolve().as_uri()]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout, [line for line in done.stderr.splitlines() if ":CONSOLE" in line]


class _Page(HTMLParser):
    """The tables (their row counts), pictures, links and the #nbp-status element of a page."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self.links, self.status = [], [], [], None
        self._in_status = False
        self.status_text = ""

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables.append(0)
        elif tag == "tr" and self.tables:
            self.tables[-1] += 1
        elif tag == "img":
            self.images.append(a["src"])
        elif tag == "a" and not a.get("href", "").startswith("#"):
            self.links.append(a["href"])
        if a.get("id") == "nbp-status":
            self.status, self._in_status = a, True

    def handle_endtag(self, tag):
        if tag == "p":
            self._in_status = False

    def handle_data(self, data):
        if self._in_status:
            self.status_text += data


def _parse(text: str) -> _Page:
    page = _Page()
    page.feed(text)
    return page


@pytest.fixture()
def results(small_scene_dir, tmp_path):
    """Two tiny results folders of the built-in small scene (random, fbe; 2 starts; 6 steps): one as
    nbp evaluate wrote it, one without coverage.png and summary.json (the page draws and computes them)."""
    res = tmp_path / "res"
    assert main(["evaluate", "--scenes", str(small_scene_dir.parent), "--policies", "random,fbe",
                 "--starts", "2", "--out", str(res), "--workers", "1"] + TINY) == 0
    bare = tmp_path / "bare"
    shutil.copytree(res, bare)
    (bare / "coverage.png").unlink()
    (bare / "summary.json").unlink()
    return res, bare


def test_report_opens_in_a_browser_with_every_table_and_picture(results, tmp_path):
    res, bare = results
    out = tmp_path / "report"
    assert main(["report", str(res), str(bare), "--out", str(out), "--no-progress"]) == 0
    index = out / "index.html"
    written = _parse(index.read_text())
    # two sections: each a configuration, a summary, a paired (random - fbe) and a scene table;
    # a coverage picture and one top-down picture per policy of the scene's first start
    assert len(written.tables) == 8 and all(rows >= 2 for rows in written.tables), written.tables
    assert len(written.images) == 6
    assert sum("topdown/" in src for src in written.images) == 4
    for ref in written.images + written.links:  # relative, inside the folder: the page can be moved
        assert "://" not in ref and not ref.startswith("/"), ref
        target = out / ref
        assert target.is_file() and target.stat().st_size > 0, ref
    if _browser() is None:
        pytest.skip(f"no chromium binary ({', '.join(BROWSERS)}) to open the page in; scripts/setup.sh installs "
                    "Debian's chromium when run as root")
    dom, console = _browse(index, tmp_path / "profile")
    assert console == [], console
    shown = _parse(dom)
    assert shown.status is not None and shown.status.get("class") == "ok", shown.status_text
    assert shown.status["data-images"] == shown.status["data-loaded"] == "6", shown.status
    assert shown.status["data-tables"] == "8" and shown.status["data-problems"] == "0", shown.status
    assert "all 6 pictures loaded" in shown.status_text

    # The checks can fail: a picture gone and a script error are both seen.
    (out / written.images[-1]).unlink()
    broken = out / "broken.html"
    broken.write_text(index.read_text().replace("</body>", "<script>no_such_function();</script></body>"))
    dom, console = _browse(broken, tmp_path / "profile")
    shown = _parse(dom)
    assert shown.status["class"] == "bad" and shown.status["data-loaded"] == "5", shown.status
    assert any("no_such_function" in line for line in console), console
    assert written.images[-1] in shown.status_text


def test_report_of_a_folder_tells_its_configuration_and_bounds_the_pictures(results, tmp_path):
    from nbp.eval.html import write_report

    res, _ = results
    index = write_report([res], tmp_path / "report", picture_scenes=0, progress=False)
    text = index.read_text()
    assert "tiny" in text and "random, fbe" in text and "source" in text  # preset, policies, code version
    page = _parse(text)
    assert len(page.images) == 1 and len(page.tables) == 4  # the coverage curve only
    assert "No top-down pictures (nbp report --picture-scenes 0)" in text

    # a summary.json edited by hand or cut short: the tables are computed from the episode files
    (res / "summary.json").write_text(json.dumps({"policies": [{"policy": "fbe"}]}))
    page = _parse(write_report([res], tmp_path / "report2", picture_scenes=0, progress=False).read_text())
    assert len(page.tables) == 4 and page.tables[1] == 3  # the summary: a header, random and fbe


def _config(folder: Path) -> None:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"sim": {"max_steps": 6}, "policies": ["fbe"]}))


@pytest.mark.parametrize("case, message", [
    ("missing", "no such folder"),
    ("file", "is a file, not a results folder"),
    ("empty", "config.json is missing"),
    ("damaged", "config.json is damaged"),
    ("no-sim", "holds no simulator settings"),
    ("no-episodes", "holds no finished episode"),
    ("out-is-results", "--out must be a folder of its own"),
    ("twice", "given twice"),
])
def test_bad_input_is_one_line_and_writes_nothing(case, message, tmp_path, capsys):
    folder = tmp_path / "in"
    out = tmp_path / "out"
    args = [str(folder)]
    if case == "file":
        folder.write_text("x")
    elif case == "empty":
        folder.mkdir()
    elif case == "damaged":
        folder.mkdir()
        (folder / "config.json").write_text("{not json")
    elif case == "no-sim":
        folder.mkdir()
        (folder / "config.json").write_text("{}")
    elif case in ("no-episodes", "out-is-results", "twice"):
        _config(folder)
        out = folder if case == "out-is-results" else out
        args += [str(folder)] if case == "twice" else []
    assert main(["report", *args, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert case == "out-is-results" or not out.exists()
