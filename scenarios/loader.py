"""Reading scenario files: YAML -> validated ``Scenario``, or a ``ScenarioError`` listing why not.

Interface: ``load_scenario(path_or_name) -> Scenario``, ``parse_scenario(data, source)``,
``shipped_scenarios() -> list[str]``, ``load_or_report(path_or_name, prog) -> Scenario | None``
(for commands: errors printed, None returned),
``DEFAULT_SCENARIO``, ``ScenarioError`` (``.errors``: one "field.path: message" per problem,
``.source``: the file). A bare name (``paper_three_drones`` or ``paper_three_drones.yaml``)
that is not an existing file resolves to the shipped copy in scenarios/data.
"""

from __future__ import annotations

import importlib.resources
import sys
from collections.abc import Hashable, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError
from pydantic_core import ErrorDetails

from scenarios.generate import GenerateError, expand_generated
from scenarios.schema import RULE_ERROR_TYPE, Scenario

DEFAULT_SCENARIO = "paper_three_drones"
_SUFFIXES = (".yaml", ".yml")


class ScenarioError(Exception):
    """A scenario that cannot be used; ``errors`` holds one "field.path: message" each."""

    def __init__(self, errors: Sequence[str], source: str = "") -> None:
        self.errors: list[str] = list(errors)
        self.source = source
        prefix = f"{source}: " if source else ""
        super().__init__("\n".join(prefix + e for e in self.errors))

    def __reduce__(self) -> tuple[type[ScenarioError], tuple[list[str], str]]:
        # rebuilt from its errors (a sweep's worker process sends it back pickled), not from
        # the joined message, which the default would split into characters
        return (ScenarioError, (self.errors, self.source))


# libyaml's parser where PyYAML was built with it: a 10,000-drone file parses in a second
# instead of ~40 s with the pure-Python one (same constructors, so the same data)
_SAFE_LOADER: type[yaml.SafeLoader] = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _UniqueKeyLoader(_SAFE_LOADER):  # type: ignore[misc, valid-type]
    """SafeLoader that refuses duplicate mapping keys (PyYAML silently keeps the last)."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict[Hashable, Any]:
    loader.flatten_mapping(node)
    seen: set[Hashable] = set()
    for key_node, _value in node.value:
        key = loader.construct_object(key_node)
        if key in seen:
            line = key_node.start_mark.line + 1
            raise ScenarioError([f"line {line}: duplicate key {key!r}"])
        seen.add(key)
    return loader.construct_mapping(node)


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping
)


def _data_dir() -> importlib.resources.abc.Traversable:
    return importlib.resources.files("scenarios") / "data"


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in scenarios/data, sorted."""
    return sorted(
        entry.name.rsplit(".", 1)[0]
        for entry in _data_dir().iterdir()
        if entry.is_file() and entry.name.endswith(_SUFFIXES)
    )


def _read_text(path_or_name: str | Path) -> tuple[str, str]:
    """(text, source label) of a file path or a shipped scenario name."""
    path = Path(path_or_name)
    if path.is_file():
        try:
            return path.read_text(encoding="utf-8"), str(path)
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError([f"cannot read file: {exc}"], str(path)) from None
    name = str(path_or_name)
    stem = name[: -len(Path(name).suffix)] if name.endswith(_SUFFIXES) else name
    if path.parent == Path(".") and stem in shipped_scenarios():
        for suffix in _SUFFIXES:
            entry = _data_dir() / (stem + suffix)
            if entry.is_file():
                return entry.read_text(encoding="utf-8"), stem
    if path.exists():
        raise ScenarioError(["not a regular file"], str(path))
    shipped = ", ".join(shipped_scenarios())
    raise ScenarioError([f"no such file or shipped scenario (shipped: {shipped})"], name)


def _format_loc(loc: Sequence[int | str]) -> str:
    return ".".join(str(part) for part in loc)


def _format_errors(exc: ValidationError) -> list[str]:
    lines: list[str] = []
    for err in exc.errors(include_url=False):
        lines += _format_error(err)
    return lines


def _format_error(err: ErrorDetails) -> list[str]:
    base = _format_loc(err["loc"])
    ctx = err.get("ctx") or {}
    if err["type"] == RULE_ERROR_TYPE and "issues" in ctx:
        out = []
        for rel, msg in ctx["issues"]:
            path = ".".join(p for p in (base, rel) if p)
            out.append(f"{path}: {msg}" if path else msg)
        return out
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown field (not in the schema; check the spelling)"
    elif err["type"] == "missing":
        msg = "required field missing"
    return [f"{base}: {msg}" if base else msg]


def parse_scenario(data: object, source: str = "") -> Scenario:
    """Validate already-parsed YAML/JSON data."""
    if not isinstance(data, dict):
        kind = "empty" if data is None else type(data).__name__
        raise ScenarioError([f"top level must be a mapping of scenario fields, got {kind}"], source)
    try:
        data = expand_generated(data)
    except GenerateError as err:
        raise ScenarioError([str(err)], source) from None
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(_format_errors(exc), source) from None


def load_scenario(path_or_name: str | Path = DEFAULT_SCENARIO) -> Scenario:
    """Load and validate a scenario file, or a shipped scenario by name."""
    text, source = _read_text(path_or_name)
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader subclass: no tags
    except ScenarioError as exc:
        raise ScenarioError(exc.errors, source) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ScenarioError([f"{where}YAML syntax error: {problem}"], source) from None
    return parse_scenario(data, source)


def load_or_report(path_or_name: str | Path | None, prog: str = "") -> Scenario | None:
    """``load_scenario`` for commands: on error print one "[prog: ]source: field.path: message"
    line per problem on stderr and return None (the caller exits 2)."""
    target = DEFAULT_SCENARIO if path_or_name is None else path_or_name
    try:
        return load_scenario(target)
    except ScenarioError as err:
        prefix = f"{prog}: " if prog else ""
        for line in err.errors:
            print(f"{prefix}{err.source or target}: {line}", file=sys.stderr)
        return None
