"""MkDocs hook: the generated reference pages.

A page holding the line `<!-- generated: scenario -->` gets every scenario key from the pydantic
models of `foxhunt.scenario` (type, unit, range, default, meaning: the fields' docstrings, whose
leading `[unit]` is the unit); one holding `<!-- generated: cli -->` gets the `--help` of every
command from the argparse parsers of `foxhunt.apps.cli`. Nothing of either is written twice.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def source_on_path() -> None:
    """This checkout's source first on sys.path (installed or not), at each use: mkdocstrings
    puts sys.path back as it found it after collecting."""
    if sys.path[:1] != [str(ROOT / "src")]:
        sys.path.insert(0, str(ROOT / "src"))


UNIT = re.compile(r"^\[([^\]]+)\]\s*")
# The scenario's tables in the order of the built-in file, each with its heading.
TABLES = (
    ("Scenario", "Top level", ""),
    ("Emitter", "[emitter]", "emitter"),
    ("Prior", "[prior]", "prior"),
    ("Measurement", "[measurement]", "measurement"),
    ("Uav", "[[uav]]", "uav"),
    ("ConstraintsCfg", "[constraints]", "constraints"),
    ("NoFly", "[constraints] no_fly = [{ ... }]", "constraints.no_fly"),
    ("PlannerCfg", "[planner]", "planner"),
    ("EstimatorCfg", "[estimator]", "estimator"),
    ("Origin", "[origin]", "origin"),
    ("MissionCfg", "[mission]", "mission"),
    ("Reference", "[reference]", "reference"),
)


def split_unit(description: str) -> tuple[str, str]:
    """'[m] The truth.' -> ('m', 'The truth.'); no unit -> ('-', description)."""
    m = UNIT.match(description)
    return (m.group(1), description[m.end() :]) if m else ("-", description)


def number(v: Any) -> str:
    """A bound or a default as the scenario file writes it: 1e7, not 1e+07."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        short = f"{v:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")
        return short if float(short) == v else repr(v)
    return str(v)


def value_range(schema: dict[str, Any]) -> str:
    """The range of a field's JSON schema: its bounds (of the items for a list), its length, its type."""
    options = [s for s in schema.get("anyOf", [schema]) if s.get("type") != "null"]
    s = options[0] if len(options) == 1 else schema
    kind = s.get("type", "table")
    if kind == "array":
        inner = value_range(s.get("items", {}))
        if s.get("maxItems") is not None:
            return f"list of at most {s['maxItems']}" + (f" ({inner})" if inner != "table" else "")
        if inner.startswith("number "):
            return f"list of numbers {inner[len('number ') :]}"
        return "list of numbers" if inner == "number" else f"list of lists ({inner})" if inner != "table" else "list"
    if kind == "boolean":
        return "true / false"
    if kind == "string":
        return f"text, at most {s['maxLength']} characters" if "maxLength" in s else "text"
    lo = (f"> {number(s['exclusiveMinimum'])}" if "exclusiveMinimum" in s else None) or (
        f">= {number(s['minimum'])}" if "minimum" in s else None
    )
    hi = (f"< {number(s['exclusiveMaximum'])}" if "exclusiveMaximum" in s else None) or (
        f"<= {number(s['maximum'])}" if "maximum" in s else None
    )
    word = "integer" if kind == "integer" else "number" if kind == "number" else kind
    bounds = ", ".join(b for b in (lo, hi) if b)
    return f"{word} {bounds}" if bounds else word


def default(field: Any) -> str:
    if field.is_required():
        return "required"
    v = field.get_default(call_default_factory=True)
    if v is None:
        return "absent"
    if hasattr(v, "model_dump") or v == []:
        return "-"
    return f"`{number(v)}`" if not isinstance(v, str) else f'`"{v}"`'


def scenario_reference() -> str:
    source_on_path()
    from foxhunt import scenario
    from foxhunt.estimators import ESTIMATORS
    from foxhunt.planning.criteria import CRITERIA
    from foxhunt.planning.planners import PLANNERS

    schema = scenario.Scenario.model_json_schema()
    defs = schema["$defs"]
    # the estimator tuning keys come from the estimators' parameter classes: say whose they are
    owners: dict[str, list[str]] = {}
    for est_name, est in ESTIMATORS.items():
        for key in est.params.model_fields:
            owners.setdefault(key, []).append(est_name)
    choices: dict[tuple[str, str], Mapping[str, Any]] = {
        ("PlannerCfg", "method"): PLANNERS,
        ("PlannerCfg", "criterion"): CRITERIA,
        ("EstimatorCfg", "method"): ESTIMATORS,
    }
    missing = set(defs) - {cls_name for cls_name, _, _ in TABLES}
    if missing:  # a new table class would otherwise be left out of the reference
        raise RuntimeError(f"docs/hooks/reference.py: TABLES lacks the scenario tables {sorted(missing)}")
    out = []
    for cls_name, heading, key in TABLES:
        cls = getattr(scenario, cls_name)
        props = schema["properties"] if cls_name == "Scenario" else defs[cls_name]["properties"]
        rows = []
        for name, field in cls.model_fields.items():
            prop = props[name]
            table = "$ref" in prop or any("$ref" in s for s in prop.get("anyOf", []))
            tables = prop.get("type") == "array" and "$ref" in prop.get("items", {})
            if table or (tables and name != "no_fly"):
                continue  # a table (or a list of tables): its own section
            unit, text = split_unit(field.description or "")
            rng = value_range(prop)
            if (cls_name, name) in choices:
                rng = " \\| ".join(f"`{c}`" for c in choices[cls_name, name])
            if cls_name == "EstimatorCfg" and name in owners:
                text = f"{', '.join(owners[name])}: {text}"
            rows.append(f"| `{name}` | {unit} | {rng} | {default(field)} | {text} |")
        out.append(f"### `{heading}`\n")
        intro = scenario.Scenario.model_fields[key].description if key in scenario.Scenario.model_fields else None
        if intro:
            out.append(intro + "\n")
        out.append("| key | unit | range | default | meaning |\n|:---|:---|:---|:---|:---|")
        out.extend(rows)
        out.append("")
    return "\n".join(out)


def cli_reference() -> str:
    source_on_path()
    from foxhunt.apps import cli

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"  # argparse wraps at the terminal's width: the page's is fixed
    try:
        parser = cli.build_parser()
        parser.prog = "foxhunt"
        (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        out = ["### `foxhunt`\n", "```text", parser.format_help().rstrip(), "```\n"]
        for name, command in sub.choices.items():
            out += [f"### `foxhunt {name}`\n", "```text", command.format_help().rstrip(), "```\n"]
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    return "\n".join(out)


def default_scenario() -> str:
    source_on_path()
    from importlib import resources

    text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    return f"```toml\n{text.rstrip()}\n```\n"


GENERATORS = {"scenario": scenario_reference, "cli": cli_reference, "default-scenario": default_scenario}


def on_page_markdown(markdown: str, **kwargs: Any) -> str:
    def expand(m: re.Match) -> str:
        return GENERATORS[m.group(1)]()

    return re.sub(r"^<!-- generated: ([\w-]+) -->$", expand, markdown, flags=re.MULTILINE)
