"""Map file formats: pure parsers that turn a file's text into a :class:`~chronofleet.shared.graph.Graph`.

Parsers take the text and a ``source`` name (usually the file name) and never touch the file
system, so the planning core stays free of I/O and tests can feed them strings.  Every malformed
input raises :class:`MapFormatError`, whose message names the source, the line (where the format
has lines to point at) and what is wrong, because a person fixing a map by hand needs all three.

Formats (see docs/formats.md, section "Maps"):

* MovingAI ``.map`` grids and ``.scen`` scenarios (:mod:`chronofleet.shared.mapformats.movingai`);
* Open-RMF navigation graph YAML (:mod:`chronofleet.shared.mapformats.rmf`);
* chronofleet's own YAML, graph form or ASCII grid form (:mod:`chronofleet.shared.mapformats.native`);
* League of Robot Runners problems: ``.json`` + map + ``.agents`` + ``.tasks``
  (:mod:`chronofleet.shared.mapformats.lorr`; its maps have MovingAI's header, and :func:`parse_map` reads
  them too, since MovingAI's reader takes LoRR's emitter cell ``E`` as free).

:func:`parse_map` picks the parser from the file suffix.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import PurePath
from typing import Any, Iterable

import yaml


class MapFormatError(ValueError):
    """A map, scenario or task file that cannot be read.

    The message reads ``"<source> line <n>: <detail>"`` (or ``"<source>: <detail>"`` when no line
    can be named); ``source``, ``line`` and ``detail`` are kept as attributes for callers that
    want to present them differently.
    """

    def __init__(self, source: str, detail: str, line: int | None = None) -> None:
        self.source = source
        self.line = line
        self.detail = detail
        where = f"{source} line {line}" if line is not None else source
        super().__init__(f"{where}: {detail}")


# -- YAML with line numbers --------------------------------------------------------------------

PathKey = str | int
"""One step of a path into a YAML document: a mapping key or a list index."""


def format_path(path: Iterable[PathKey]) -> str:
    """Render a document path the way a person would write it: ``edges[3].to``."""
    text = ""
    for key in path:
        if isinstance(key, int):
            text += f"[{key}]"
        else:
            text += f".{key}" if text else str(key)
    return text or "document"


@dataclass
class YamlDocument:
    """A parsed YAML document together with its node tree, so errors can cite line numbers.

    ``yaml.safe_load`` forgets where values came from; keeping the composed node tree lets a
    parser say "line 42: edges[3]: unknown node 'Z'" instead of just the entry.
    """

    source: str
    data: Any
    root: yaml.Node | None

    def line(self, path: Iterable[PathKey]) -> int | None:
        """1-based line of the entry at ``path`` (its ``key:`` for mapping values), or of the
        nearest ancestor that can be found."""
        node = self.root
        if node is None:
            return None
        line = node.start_mark.line + 1
        for key in path:
            child: yaml.Node | None = None
            if isinstance(node, yaml.SequenceNode) and isinstance(key, int):
                if 0 <= key < len(node.value):
                    child = node.value[key]
                    line = child.start_mark.line + 1
            elif isinstance(node, yaml.MappingNode):
                for key_node, value_node in node.value:
                    if isinstance(key_node, yaml.ScalarNode) and key_node.value == str(key):
                        child = value_node
                        line = key_node.start_mark.line + 1  # where "key:" is written
                        break
            if child is None:
                break
            node = child
        return line

    def error(self, path: Iterable[PathKey], detail: str) -> MapFormatError:
        """A :class:`MapFormatError` for the entry at ``path``, with its line when known."""
        path = tuple(path)
        return MapFormatError(self.source, f"{format_path(path)}: {detail}", self.line(path))


def load_yaml(text: str, source: str) -> YamlDocument:
    """Parse ``text`` with PyYAML's safe loader, keeping the node tree for line numbers.

    Syntax errors become :class:`MapFormatError` with PyYAML's line number.  Repeated keys in one
    mapping are an error too: PyYAML would silently keep the last, hiding a typo or a bad merge.
    """
    loader = yaml.SafeLoader(text)
    try:
        root = loader.get_single_node()
        if root is not None:
            _reject_duplicate_keys(root, source)
        data = loader.construct_document(root) if root is not None else None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        problem = exc.problem or exc.context or "invalid YAML"
        line = mark.line + 1 if mark is not None else None
        if exc.context and exc.context_mark is not None and exc.context_mark.line + 1 != line:
            problem += f" ({exc.context} that starts on line {exc.context_mark.line + 1})"
        raise MapFormatError(source, f"YAML syntax error: {problem}", line) from None
    except yaml.YAMLError as exc:
        raise MapFormatError(source, f"YAML error: {exc}") from None
    finally:
        loader.dispose()
    return YamlDocument(source, data, root)


def _reject_duplicate_keys(root: yaml.Node, source: str) -> None:
    """Raise if any mapping in the tree has the same scalar key twice."""
    stack = [root]
    seen_nodes: set[int] = set()
    while stack:
        node = stack.pop()
        if id(node) in seen_nodes:  # aliases can make the tree a DAG
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.MappingNode):
            keys: dict[str, int] = {}
            for key_node, value_node in node.value:
                if isinstance(key_node, yaml.ScalarNode):
                    first = keys.get(key_node.value)
                    if first is not None:
                        raise MapFormatError(
                            source,
                            f"key {key_node.value!r} appears twice in one mapping "
                            f"(first on line {first})",
                            key_node.start_mark.line + 1,
                        )
                    keys[key_node.value] = key_node.start_mark.line + 1
                stack.append(value_node)
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(node.value)


# -- dispatch ------------------------------------------------------------------------------------
# The parsers import MapFormatError and the YAML helpers from this module, so they are imported
# only after those are defined.

from chronofleet.shared.graph import Graph  # noqa: E402
from chronofleet.shared.mapformats.movingai import (  # noqa: E402
    ScenAgent,
    check_scen_on_graph,
    parse_movingai_map,
    parse_scen,
)
from chronofleet.shared.mapformats.lorr import (  # noqa: E402
    DelayConfig,
    LorrInstance,
    LorrProblem,
    build_lorr_instance,
    parse_lorr_map,
    parse_lorr_problem,
)
from chronofleet.shared.mapformats.native import parse_native  # noqa: E402
from chronofleet.shared.mapformats.rmf import parse_rmf  # noqa: E402

MAP_SUFFIXES = (".map", ".yaml", ".yml")


def parse_map(
    text: str, source: str, *, eight_connected: bool = False, level: str | None = None
) -> Graph:
    """Parse a map file of any supported format, chosen by the suffix of ``source``.

    ``.map`` is a MovingAI grid; ``.yaml``/``.yml`` is an Open-RMF nav graph if its top level has
    ``levels``, else a native chronofleet map.  ``eight_connected`` asks for diagonal moves on
    grid maps (a native grid that states ``connectivity`` itself must agree); ``level`` picks the
    level of an RMF nav graph.  Options that cannot apply to the file are errors rather than
    silently ignored, so a mistaken command line does not produce a different map than intended.
    """
    suffix = PurePath(source).suffix.lower()
    if suffix == ".map":
        if level is not None:
            raise MapFormatError(source, f"level={level!r} applies only to Open-RMF nav graphs")
        return parse_movingai_map(text, source, eight_connected=eight_connected)
    if suffix in (".yaml", ".yml"):
        document = load_yaml(text, source)
        if isinstance(document.data, dict) and "levels" in document.data:
            if eight_connected:
                raise MapFormatError(
                    source, "eight_connected applies only to grid maps, not to an RMF nav graph"
                )
            return parse_rmf(text, source, level=level)
        if level is not None:
            raise MapFormatError(source, f"level={level!r} applies only to Open-RMF nav graphs")
        return parse_native(text, source, eight_connected=eight_connected)
    if suffix == ".scen":
        raise MapFormatError(source, "this is a MovingAI scenario, not a map (use parse_scen)")
    raise MapFormatError(
        source,
        f"cannot tell the map format from the name (suffix {suffix or 'none'!r}); "
        f"expected one of {', '.join(MAP_SUFFIXES)}",
    )


__all__ = [
    "DelayConfig",
    "LorrInstance",
    "LorrProblem",
    "MAP_SUFFIXES",
    "MapFormatError",
    "ScenAgent",
    "YamlDocument",
    "build_lorr_instance",
    "check_scen_on_graph",
    "format_path",
    "load_yaml",
    "parse_lorr_map",
    "parse_lorr_problem",
    "parse_map",
    "parse_movingai_map",
    "parse_native",
    "parse_rmf",
    "parse_scen",
]
