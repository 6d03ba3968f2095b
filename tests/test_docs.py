"""The README and the documentation pages against what foxhunt does: the summary.json keys of the
Output files page are the keys `run` and `montecarlo` write, the README's command list and the
generated command-line reference name every command and option, the generated scenario reference
documents every key, and links stay inside the repository and land on a file (and heading) that
exists. (`mkdocs build --strict` itself: tests/test_docs_site.py.)"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io as stdio
import json
import re
import typing
from importlib import resources
from pathlib import Path

import pytest
from pydantic import BaseModel

from foxhunt.apps import cli

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
OUTPUTS = (ROOT / "docs" / "reference" / "outputs.md").read_text(encoding="utf-8")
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
    """The `summary.json` bullets of the Output files page (run's, then montecarlo's), one string each."""
    lines = OUTPUTS.splitlines()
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


def test_docs_document_every_key_of_runs_summary_json(tmp_path):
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


def test_docs_document_every_key_of_montecarlos_summary_json(tmp_path):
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


def reference_hook():
    """docs/hooks/reference.py, the generator of the reference pages."""
    spec = importlib.util.spec_from_file_location("docs_reference_hook", ROOT / "docs" / "hooks" / "reference.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readmes_command_list_names_every_command_once_in_the_order_of_help():
    block = section(README, "## Commands").split("```")[1]
    listed = re.findall(r"^foxhunt (\w+) ", block, flags=re.MULTILINE)
    assert listed == list(subcommands())


def test_cli_reference_holds_every_option_of_every_command():
    page = reference_hook().cli_reference()
    for command, parser in subcommands().items():
        usage = page.split(f"### `foxhunt {command}`\n", 1)[1].split("\n### ", 1)[0]
        options = {s for a in parser._actions for s in a.option_strings if s.startswith("--")}
        assert options and options <= set(re.findall(r"--[a-z][a-z-]*", usage)), command


def scenario_fields(model, prefix=""):
    """(dotted key, FieldInfo) of every key of a scenario table and of the tables inside it."""
    for name, field in model.model_fields.items():
        yield prefix + name, field
        args = typing.get_args(field.annotation) or (field.annotation,)
        args = tuple(a for t in args for a in (typing.get_args(t) or (t,)))  # X | None, list[X]
        for table in [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)][:1]:
            yield from scenario_fields(table, prefix + name + ".")


def test_every_scenario_key_has_a_meaning_and_a_row_in_the_reference():
    from foxhunt.scenario import Scenario

    undocumented = [key for key, field in scenario_fields(Scenario) if not (field.description or "").strip()]
    assert undocumented == []
    page = reference_hook().scenario_reference()
    rows = set(re.findall(r"^\| `(\w+)` \|", page, flags=re.MULTILINE))
    tables = {"emitter", "prior", "measurement", "uav", "constraints", "planner", "estimator", "origin", "mission"}
    leaves = {key.rsplit(".", 1)[-1] for key, _ in scenario_fields(Scenario)} - tables - {"reference"}
    assert leaves <= rows


def test_sweep_figures_units_are_the_scenario_references():
    from foxhunt.apps.sweep import KEY_UNITS
    from foxhunt.scenario import Scenario

    hook = reference_hook()
    units = {}
    for key, field in scenario_fields(Scenario):
        unit, _ = hook.split_unit(field.description or "")
        if unit != "-":
            units[key] = unit
    assert {k: v for k, v in KEY_UNITS.items() if k in units} == {k: units[k] for k in KEY_UNITS if k in units}
    assert set(KEY_UNITS) <= set(units), set(KEY_UNITS) - set(units)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {slug(h) for h in re.findall(r"^#+ (.+)$", path.read_text(encoding="utf-8"), flags=re.MULTILINE)}


@pytest.mark.parametrize(
    "doc", ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").rglob("*.md"))]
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


def test_help_points_to_a_documentation_page_that_exists(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    (name,) = re.findall(r"the documentation's page (docs/\S+\.md)", help_text)
    assert (ROOT / name).is_file()
    for command, parser in subcommands().items():
        for page in re.findall(r"docs/[\w/.-]+\.md", " ".join(parser.format_help().split())):
            assert (ROOT / page).is_file(), f"foxhunt {command} --help: {page}"
    assert (ROOT / "docs" / "SPEC.md").read_text(encoding="utf-8").splitlines()[2] == "# foxhunt — specification"


def top_level_keys(bullet: str) -> set[str]:
    """The backticked keys of a bullet outside parentheses (those name the keys inside a key)."""
    while (inner := re.sub(r"\([^()]*\)", "", bullet)) != bullet:
        bullet = inner
    return keys(bullet)


def test_docs_document_every_key_of_locates_json(tmp_path):
    from _flight import SimulatedFlight, scenario_text, write_log

    page = (ROOT / "docs" / "reference" / "flight-data.md").read_text(encoding="utf-8")
    lines = page.splitlines()
    start = lines.index(next(line for line in lines if line.startswith("- `locate.json`:")))
    end = next(j for j in range(start + 1, len(lines)) if not lines[j].startswith("  "))
    documented = top_level_keys(" ".join(lines[start:end]).split(":", 1)[1])
    assert {"fit", "batch_map", "warning"} <= documented
    flight = SimulatedFlight(tmp_path, scenario_text(duration=10.0))
    log = write_log(tmp_path / "log.csv", flight.log_rows())
    code, _, err = invoke(["locate", str(log), "--scenario", str(flight.scenario), "--out", str(tmp_path / "loc")])
    assert code == 0, err
    assert set(json.loads((tmp_path / "loc" / "locate.json").read_text())) == documented
