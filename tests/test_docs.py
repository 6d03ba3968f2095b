"""The README against what foxhunt does: the summary.json keys it documents
are the keys `run` and `montecarlo` write, the Commands synopsis lists every option, and links
stay inside the repository and land on a file (and heading) that exists."""

from __future__ import annotations

import argparse
import contextlib
import io as stdio
import json
import re
from importlib import resources
from pathlib import Path

import pytest

from foxhunt.apps import cli

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
NAME = re.compile(r"`([a-z][a-z0-9_]*)`")  # a backticked key; `[origin]`, `--qgc-plan`, `metrics.csv` are not


def invoke(argv: list[str]) -> tuple[int, str, str]:
    out, err = stdio.StringIO(), stdio.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def section(text: str, heading: str) -> str:
    """From the heading line to the next heading of the same or a higher level."""
    level = heading.split(" ")[0]
    start = text.index(f"\n{heading}\n")
    end = re.search(rf"\n#{{1,{len(level)}}} ", text[start + 1 :])
    return text[start : start + 1 + end.start()] if end else text[start:]


def summary_bullets() -> list[str]:
    """The `summary.json` bullets of the Output files section (run's, then montecarlo's), one string each."""
    lines = section(README, "## Output files").splitlines()
    bullets = []
    for i, line in enumerate(lines):
        if line.startswith("- `summary.json`"):
            j = i + 1
            while j < len(lines) and lines[j].startswith("  "):
                j += 1
            bullets.append(" ".join(" ".join(lines[i:j]).split()))  # one line, single spaces
    return bullets


def keys(text: str) -> set[str]:
    return set(NAME.findall(text))


def short_scenario(tmp: Path, extra: str = "") -> Path:
    text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    assert text.count("duration = 300.0") == 1
    path = tmp / "s.toml"
    path.write_text(text.replace("duration = 300.0", "duration = 10.0") + extra, encoding="utf-8")
    return path


def test_readme_documents_every_key_of_runs_summary_json(tmp_path):
    run, _ = summary_bullets()
    base, rest = run.split("with an `[origin]` also")
    geodetic, qgc = rest.split("with `--qgc-plan` also")
    assert "first_time_error_below_50m" in keys(base)  # the key that was missing
    code, _, err = invoke(["run", str(short_scenario(tmp_path)), "--out", str(tmp_path / "plain")])
    assert code == 0, err
    assert set(json.loads((tmp_path / "plain" / "summary.json").read_text())) == keys(base)
    origin = "\n[origin]\nlatitude = 47.0\nlongitude = 8.0\naltitude = 400.0\n"
    (tmp_path / "geo").mkdir()
    code, _, err = invoke(
        ["run", str(short_scenario(tmp_path / "geo", origin)), "--out", str(tmp_path / "geo" / "o"), "--qgc-plan"]
    )
    assert code == 0, err
    written = set(json.loads((tmp_path / "geo" / "o" / "summary.json").read_text()))
    assert written == keys(base) | keys(geodetic) | keys(qgc)
    assert keys(geodetic) == {"final_estimate_lat", "final_estimate_lon"} and keys(qgc) == {"qgc_plans"}


def test_readme_documents_every_key_of_montecarlos_summary_json(tmp_path):
    _, mc = summary_bullets()
    top, entry = mc.split("Each entry of `configs`")
    assert {"chunk_size", "runs_file"} <= keys(top)  # the keys that were missing
    code, _, err = invoke(
        [
            "montecarlo",
            str(short_scenario(tmp_path)),
            "--runs",
            "2",
            "--planner",
            "gradient",
            "straight",
            "--out",
            str(tmp_path / "mc"),
            "--no-progress",
        ]
    )
    assert code == 0, err
    summary = json.loads((tmp_path / "mc" / "summary.json").read_text())
    assert set(summary) == keys(top)
    assert len(summary["configs"]) == 2
    for row in summary["configs"]:
        assert set(row) == keys(entry)


def subcommands() -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_commands_synopsis_lists_every_option_of_every_command():
    block = section(README, "## Commands").split("```")[1]
    documented: dict[str, str] = {}
    name = None
    for line in block.splitlines():
        if m := re.match(r"foxhunt (\w+)", line):
            name = m.group(1)
            documented[name] = documented.get(name, "") + line.split("#")[0]
        elif line.startswith(" ") and name is not None:
            documented[name] += line.split("#")[0]
        else:
            name = None
    for command, parser in subcommands().items():
        options = {s for a in parser._actions for s in a.option_strings if s.startswith("--") and s != "--help"}
        assert options == set(re.findall(r"--[a-z][a-z-]*", documented.get(command, ""))), command


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {slug(h) for h in re.findall(r"^#+ (.+)$", path.read_text(encoding="utf-8"), flags=re.MULTILINE)}


@pytest.mark.parametrize(
    "doc", ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))]
)
def test_links_stay_in_the_repository_and_resolve(doc):
    path = ROOT / doc
    for target, anchor in re.findall(r"\]\(([^)#\s]*)(#[^)\s]*)?\)", path.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target):
            continue  # https:, mailto:
        dest = (path.parent / target).resolve() if target else path
        assert dest.is_relative_to(ROOT) and dest.exists(), f"{doc}: ({target}) does not resolve in the repository"
        if anchor and dest.suffix == ".md":
            assert anchor[1:] in anchors(dest), f"{doc}: ({target}{anchor}): no such heading"


def test_help_points_to_a_readme_section_that_exists(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    (name,) = re.findall(r"the README's section '([^']+)'", help_text)
    assert f"\n## {name}\n" in README
    assert (ROOT / "docs" / "SPEC.md").read_text(encoding="utf-8").splitlines()[2] == "# foxhunt — specification"
