"""Read a scenario file (YAML) into a validated :class:`~planning.scenario.Scenario`.

Reading is the shell's job; validation is :func:`planning.scenario_schema.parse_scenario`.
Every failure -- a missing or unreadable file, a YAML syntax error (with its
line and column), a key written twice, an invalid scenario -- is a
:class:`~planning.errors.ScenarioError` whose one-line message starts with the
file name.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from planning.errors import ScenarioError
from planning.scenario import Scenario
from planning.scenario_schema import parse_scenario

__all__ = ["load_scenario", "read_scenario_mapping"]


# libyaml's parser when PyYAML was built with it (about 10x faster), else pure Python;
# both construct only plain data (the "safe" constructor).
_SafeLoader: type[yaml.SafeLoader] = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _StrictLoader(_SafeLoader):  # type: ignore[valid-type,misc]
    """A safe YAML loader that refuses a key written twice in one mapping.

    Plain ``safe_load`` keeps the last value silently, which hides typos such as
    two ``max_velocity`` lines in one vehicle.
    """


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
        try:
            hash(key)
        except TypeError:
            continue  # the base constructor reports unhashable keys itself
        line = key_node.start_mark.line + 1
        if key in seen:
            raise _DuplicateKeyError(
                None, None,
                f"key {key!r} is written twice (first on line {seen[key]})",
                key_node.start_mark)
        seen[key] = line
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


class _DuplicateKeyError(yaml.constructor.ConstructorError):
    """A key written twice in one mapping."""


def _yaml_reason(exc: yaml.MarkedYAMLError) -> str:
    """One line: where the problem is, what it is, and where the enclosing construct began."""
    mark = exc.problem_mark or exc.context_mark
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    if isinstance(exc, _DuplicateKeyError):
        return f"{where}{exc.problem}"
    what = " ".join(str(exc.problem or exc.context or "invalid YAML").split())
    reason = f"{where}YAML syntax error: {what}"
    ctx = exc.context_mark
    if exc.context and ctx is not None and mark is not None and ctx.line != mark.line:
        reason += f" ({' '.join(str(exc.context).split())} that began on line {ctx.line + 1})"
    return reason


def read_scenario_mapping(path: str | os.PathLike[str]) -> Any:
    """The parsed YAML of ``path`` (not yet validated).

    Raises:
        ScenarioError: the file is missing, unreadable, not UTF-8, or not valid YAML.
    """
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError("", "no such file", source) from None
    except IsADirectoryError:
        raise ScenarioError("", "is a directory, not a scenario file", source) from None
    except UnicodeDecodeError as exc:
        raise ScenarioError("", f"not a UTF-8 text file ({exc.reason} at byte {exc.start})",
                            source) from None
    except OSError as exc:
        raise ScenarioError("", f"cannot read: {exc.strerror or exc}", source) from None
    try:
        data = yaml.load(text, Loader=_StrictLoader)  # noqa: S506 -- a safe loader
    except yaml.MarkedYAMLError as exc:
        raise ScenarioError("", _yaml_reason(exc), source) from None
    except yaml.YAMLError as exc:
        raise ScenarioError("", f"YAML syntax error: {' '.join(str(exc).split())}", source) from None
    if data is None:
        raise ScenarioError("", "the file is empty; a scenario needs at least the keys "
                            "name, timing, workspace, vehicles, safety", source)
    return data


def _path_tokens(key_path: str) -> list[str | int]:
    """``vehicles[1].max_velocity`` -> ``["vehicles", 1, "max_velocity"]``."""
    tokens: list[str | int] = []
    for part in key_path.replace("]", "").replace("[", ".").split("."):
        if part:
            tokens.append(int(part) if part.isdigit() else part)
    return tokens


def _line_of(text: str, key_path: str) -> int | None:
    """The 1-based line where ``key_path`` is written in ``text`` (or its deepest present parent)."""
    try:
        node = yaml.compose(text, Loader=_StrictLoader)
    except yaml.YAMLError:
        return None
    if node is None:
        return None
    line = node.start_mark.line + 1
    for token in _path_tokens(key_path):
        if isinstance(node, yaml.MappingNode) and isinstance(token, str):
            for key_node, value_node in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.value == token:
                    line = key_node.start_mark.line + 1
                    node = value_node
                    break
            else:
                return line
        elif isinstance(node, yaml.SequenceNode) and isinstance(token, int) and token < len(node.value):
            node = node.value[token]
            line = node.start_mark.line + 1
        else:
            return line
    return line


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read and validate the scenario file at ``path``.

    Raises:
        ScenarioError: anything wrong with the file, as one line
            ``FILE: key.path: reason (line N)``.
    """
    data = read_scenario_mapping(path)
    try:
        return parse_scenario(data, str(path))
    except ScenarioError as exc:
        # Only on failure: find where the offending key is written, for the message.
        line = _line_of(Path(path).read_text(encoding="utf-8"), exc.key_path)
        if line is None:
            raise
        raise ScenarioError(exc.key_path, f"{exc.reason} (line {line})", exc.source) from None
