"""``python -m benchmarks.report``: the results tables are rendered from the JSONs, never written by hand.

The first test is the one that matters day to day: it fails when ``docs/results.md`` or the README's
headline block differs from what the committed ``benchmarks/results/*.json`` render (run
``python -m benchmarks.report`` and commit the result).

What the report refuses (exit 2, one line ``error: ...`` on stderr, nothing written):

- a results file without ``provenance`` (the command and commit that produced it);
- a results file that no table reads (remove it: git keeps it);
- a results file that a table reads and that is missing;
- a results file that is not JSON;
- a latency file of another preset than the column it fills;
- ``--results`` that is not a folder;
- ``--out`` that is a folder (what is in it is left alone);
- a README without the results markers.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOC = ROOT / "docs" / "results.md"
README = ROOT / "README.md"


def report(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "benchmarks.report", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_committed_tables_are_what_the_results_render() -> None:
    run = report("--check")
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout == ""


def test_check_prints_the_diff_and_fails_when_the_tables_differ(tmp_path: Path) -> None:
    doc = tmp_path / "results.md"
    edited = DOC.read_text().replace("| `kmeans` (the paper's, default) |", "| `kmeans` (edited by hand) |", 1)
    assert edited != DOC.read_text()
    doc.write_text(edited)
    run = report("--check", "--out", doc)
    assert run.returncode == 1
    assert "-| `kmeans` (edited by hand) |" in run.stdout
    assert "+| `kmeans` (the paper's, default) |" in run.stdout
    assert doc.read_text() == edited  # --check writes nothing


def test_rendering_writes_the_committed_tables(tmp_path: Path) -> None:
    doc, readme = tmp_path / "docs" / "results.md", tmp_path / "README.md"
    shutil.copy(README, readme)
    run = report("--out", doc, "--readme", readme)
    assert run.returncode == 0, run.stderr
    assert doc.read_text() == DOC.read_text()
    assert readme.read_text() == README.read_text()
    assert report("--check", "--out", doc, "--readme", readme).returncode == 0


def test_every_headline_number_of_the_readme_is_in_the_results() -> None:
    text = README.read_text()
    block = text[text.index("<!-- results: begin") : text.index("<!-- results: end -->")]
    figures = [row.split("|")[2] for row in block.splitlines() if row.startswith("| ") and "---" not in row][1:]
    numbers = [n for f in figures for n in re.findall(r"\d+(?:[./]\d+)?", f)]
    assert len(numbers) >= 10
    doc = DOC.read_text()
    assert [n for n in numbers if n not in doc] == []


def test_every_result_file_names_the_command_and_commit_that_produced_it() -> None:
    for path in sorted(RESULTS.glob("*.json")):
        prov = json.loads(path.read_text())["provenance"]
        assert prov["command"].startswith("python -m "), path.name
        assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", prov["commit"]), path.name


def _stripped(results: Path) -> None:
    data = json.loads((results / "simulation.json").read_text())
    del data["provenance"]
    (results / "simulation.json").write_text(json.dumps(data))


def _relabelled(results: Path) -> None:
    data = json.loads((results / "localization_view.json").read_text())
    data["localizer"] = "default"
    (results / "localization_view.json").write_text(json.dumps(data))


REFUSALS = {
    "no provenance": (_stripped, [], 'results/simulation.json: no "provenance" with the command and commit'),
    "a file no table reads": (lambda r: (r / "extra.json").write_text("{}"), [], "extra.json: no table reads it"),
    "a file a table reads is missing": (lambda r: (r / "sweep.json").unlink(), [], "sweep.json: missing"),
    "not JSON": (lambda r: (r / "appearance.json").write_text("{"), [], "appearance.json: not readable JSON"),
    "a latency file of another preset": (
        _relabelled,
        [],
        "localization_view.json: the default preset with kmeans, not view with kmeans",
    ),
    "--results not a folder": (lambda r: None, ["--results", "README.md"], "--results README.md: not a folder"),
    "--out a folder": (lambda r: None, ["--out", "{tmp}/outdir"], "is a folder; name a file"),
    "README without markers": (lambda r: None, ["--readme", "{tmp}/plain.md"], "plain.md: no results markers"),
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_refused_inputs(case: str, tmp_path: Path) -> None:
    mutate, extra, message = REFUSALS[case]
    results = tmp_path / "results"
    shutil.copytree(RESULTS, results)
    mutate(results)
    (tmp_path / "outdir").mkdir()
    marker = tmp_path / "outdir" / "marker"
    marker.write_text("keep")
    (tmp_path / "plain.md").write_text("# no markers\n")
    readme = tmp_path / "README.md"
    shutil.copy(README, readme)
    out = tmp_path / "out" / "results.md"
    args = ["--results", results, "--out", out, "--readme", readme, *(a.format(tmp=tmp_path) for a in extra)]
    run = report(*args)
    assert run.returncode == 2, run.stdout + run.stderr
    assert run.stderr.startswith("error: ") and run.stderr.count("\n") == 1, run.stderr
    assert message in run.stderr
    assert not out.exists() and not out.parent.exists()
    assert readme.read_text() == README.read_text() and marker.read_text() == "keep"
