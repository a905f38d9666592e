"""``chronofleet render``: pictures of a plan, a coordinator timeline or a recorded swarm run.

All three are plan documents (docs/formats.md, "Plans and timelines"), so one renderer serves
them: a PNG still (by default the final step with every robot's whole route as a trail, which is
the picture people want in a report) or a GIF over all steps (the one that shows *when* robots
wait for each other, which a still cannot).

The module is split so that each part can be used and tested on its own:

* :func:`build_scene` checks the document against the map and turns every robot's path into one
  (x, y) position per step.  It is pure and needs no matplotlib.
* :func:`render_frames` draws the map once and then, for each step asked for, moves the robots,
  trails and title on the same figure; :func:`draw_still` and :func:`write_gif` consume it.
* :func:`render_run_png` is the one-call form for other commands (``chronofleet demo``).

matplotlib is imported inside the drawing functions, and figures are built on an Agg canvas
directly (no pyplot, no global backend switch), so importing :mod:`chronofleet.coordinator.cli` stays fast
and rendering works on machines without a display and inside other programs.
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence

from chronofleet.coordinator.errors import UsageError
from chronofleet.shared.graph import Graph
from chronofleet.shared.plan import Plan, is_edge_position, split_edge_position

if TYPE_CHECKING:  # only for type hints; never imported at run time here
    from matplotlib.figure import Figure

DEFAULT_TRAIL = 8
DEFAULT_FPS = 8.0
DEFAULT_MAX_FRAMES = 300
DEFAULT_PNG_DPI = 120.0
DEFAULT_GIF_DPI = 80.0
MAX_LABELLED_NODES = 60
"""Waypoint graphs up to this many nodes get their node ids written next to them."""
MIN_LABELLED_DOT_PT = 9.0
"""Robots get a label on their dot when the dot is at least this wide (points): below, text is a smudge."""
MAX_ID_LABEL = 3
"""Ids up to this many characters are written on the dots; longer ones become numbers with a legend."""
MAX_LEGEND_ROWS = 60
"""Legend entries drawn beside the map; beyond them one line says how many more there are."""
LEGEND_ROW_IN = 0.19
LEGEND_COLUMN_IN = 1.7
TITLE_IN = 0.45
CAPTION_IN = 0.3
"""Inches above the map for the title and below it for the caption line."""
FULL_TRAIL_MIN_ALPHA = 0.35
"""The oldest part of a whole-route trail stays this visible, so a route can still be read."""

Point = tuple[float, float]


class SceneError(UsageError, ValueError):
    """A document that cannot be drawn on the map given (or an output that cannot be written):
    one line, exit code 2.  A ValueError too, for callers that draw documents of their own."""


# -- the scene: positions per step, no drawing ------------------------------------------------

@dataclass
class RobotTrack:
    """One robot as the pictures need it: where it is at every step, where it wants to go."""

    id: str
    colour_index: int
    positions: list[Point]
    """``positions[t]`` is the robot's point at step ``start_step + t``, for every t of the scene."""
    goal: Point
    unplanned: bool = False


@dataclass
class Scene:
    """Everything the drawing needs, already checked against the map."""

    graph: Graph
    robots: list[RobotTrack]
    start_step: int
    steps: int
    """Number of steps drawn: frame ``t`` shows step ``start_step + t`` for ``t < steps``."""
    planner: str = ""

    @property
    def last_step(self) -> int:
        return self.start_step + self.steps - 1


def _natural_key(text: str) -> list[Any]:
    """Sort "2" before "10": robot ids are usually numbers written as strings."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def _lane_fractions(run: int, tau: int, cut_before: bool, cut_after: bool) -> list[float]:
    """How far along its lane a robot is at each of ``run`` consecutive ``"u->v"`` entries.

    A complete traversal (the source node before the run, the target after it) has ``run``
    entries for ``run + 1`` steps of travel, so entry ``k`` (from 1) is ``k / (run + 1)`` of the
    way; counting the entries rather than trusting the lane length keeps recorded runs right when
    a late robot spent longer on the lane than planned.  A timeline cut off in the middle of a
    lane has lost the first entries of the run (or a document may end on a lane), and then the
    lane's own step count ``tau`` says where the robot was.
    """
    if cut_before and not cut_after and tau > run:
        return [(tau - run + k) / tau for k in range(run)]
    if cut_after and not cut_before and tau > run:
        return [(k + 1) / tau for k in range(run)]
    return [(k + 1) / (run + 1) for k in range(run)]


def path_points(graph: Graph, path: Sequence[str], where: str = "path") -> list[Point]:
    """The (x, y) point of every entry of ``path``, lanes interpolated between their ends.

    Raises :class:`SceneError` naming ``where`` and the entry if a node or lane is not on ``graph``: a
    plan drawn on the wrong map must fail loudly, not produce a plausible-looking picture.
    """
    nodes = graph.nodes
    points: list[Point] = []
    i = 0
    while i < len(path):
        entry = path[i]
        if not is_edge_position(entry):
            if entry not in nodes:
                raise SceneError(f"{where}[{i}]: {entry!r} is not a node of map {graph.name!r}")
            node = nodes[entry]
            points.append((node.x, node.y))
            i += 1
            continue
        source, target = split_edge_position(entry)
        for end in (source, target):
            if end not in nodes:
                raise SceneError(f"{where}[{i}]: {entry!r}: {end!r} is not a node of map {graph.name!r}")
        if not graph.has_edge(source, target):
            raise SceneError(f"{where}[{i}]: {entry!r} is not a lane of map {graph.name!r}")
        j = i
        while j < len(path) and path[j] == entry:
            j += 1
        cut_before = i == 0 or path[i - 1] != source
        cut_after = j == len(path) or path[j] != target
        a, b = nodes[source], nodes[target]
        for f in _lane_fractions(j - i, graph.edge(source, target).steps, cut_before, cut_after):
            points.append((a.x + f * (b.x - a.x), a.y + f * (b.y - a.y)))
        i = j
    return points


def build_scene(graph: Graph, doc: Plan | dict[str, Any], source: str = "plan") -> Scene:
    """Check ``doc`` (a :class:`Plan` or its document) against ``graph`` and lay out every step.

    Every error is a :class:`SceneError` that starts with ``source`` (the file name) and says what is
    wrong, so the command line can print it as one line.  Robots get their colours by natural
    order of their ids, not by their place in the file, so that the plan, the coordinator's
    timeline and the recorded run of the same fleet show each robot in the same colour.
    """
    try:
        plan = doc if isinstance(doc, Plan) else Plan.from_dict(doc)
    except ValueError as exc:
        raise SceneError(f"{source}: {exc}") from None

    ids = [r.id for r in plan.robots] + [u.id for u in plan.unplanned]
    colour_of = {rid: i for i, rid in enumerate(sorted(set(ids), key=_natural_key))}

    def point(node_id: str, where: str) -> Point:
        if node_id not in graph.nodes:
            raise SceneError(f"{source}: {where} {node_id!r} is not a node of map {graph.name!r}")
        node = graph.nodes[node_id]
        return (node.x, node.y)

    tracks: list[RobotTrack] = []
    try:
        for r in plan.robots:
            where = f"robot {r.id}"
            points = path_points(graph, r.path, f"{where}: path")
            tracks.append(RobotTrack(r.id, colour_of[r.id], points, point(r.goal, f"{where}: goal")))
            point(r.start, f"{where}: start")
        for u in plan.unplanned:
            where = f"unplanned robot {u.id}"
            start = point(u.start, f"{where}: start")
            tracks.append(RobotTrack(u.id, colour_of[u.id], [start], point(u.goal, f"{where}: goal"),
                                     unplanned=True))
    except ValueError as exc:
        message = str(exc)
        if not message.startswith(f"{source}: "):
            message = f"{source}: {message}"
        if plan.map and plan.map != graph.name:
            message += f" (the document was made on map {plan.map!r})"
        raise SceneError(message) from None

    steps = max((len(t.positions) for t in tracks), default=1)
    for t in tracks:  # after its last entry a robot parks; an unplanned one never moves
        t.positions.extend([t.positions[-1]] * (steps - len(t.positions)))
    return Scene(graph, tracks, plan.start_step, steps, plan.planner)


# -- drawing -----------------------------------------------------------------------------------

def robot_colours(count: int) -> list[tuple[float, float, float, float]]:
    """tab20, dark shades first and then the light ones, cycling.

    tab20 lists each hue dark-then-light; taking it in that order would give robots 0 and 1 two
    shades of blue.  Reordered, the first ten robots get ten clearly different hues.
    """
    from matplotlib import colormaps

    tab20 = [colormaps["tab20"](i) for i in range(20)]
    ordered = tab20[0::2] + tab20[1::2]
    return [ordered[i % len(ordered)] for i in range(count)]


@dataclass
class _Layout:
    """Figure size and marker sizes, derived from the map so that any map reads well."""

    figsize: tuple[float, float]
    xlim: tuple[float, float]
    ylim: tuple[float, float]
    unit_pt: float
    """Length of one map unit (one grid cell) in points, for sizing markers."""


def _layout(graph: Graph, size_in: float | None = None) -> _Layout:
    """Size the figure from the map's extent: equal aspect, about 8 in on the long side.

    Big grids get a larger figure (up to 14 in) so that a cell stays a few pixels wide.  Labelled
    waypoint graphs get room on the right for the labels of the east-most nodes.
    """
    if graph.grid is not None:
        width, height = graph.grid.width, graph.grid.height
        # row 0 at the top, as in MovingAI files: the y limits are given top-down
        xlim, ylim = (-0.5, width - 0.5), (height - 0.5, -0.5)
        span_x, span_y = float(width), float(height)
    else:
        xs = [n.x for n in graph.nodes.values()]
        ys = [n.y for n in graph.nodes.values()]
        span = max(max(xs) - min(xs), max(ys) - min(ys))
        pad = 0.08 * span if span > 0 else 1.0
        xlim = (min(xs) - pad, max(xs) + pad)
        ylim = (min(ys) - pad, max(ys) + pad)
        span_x, span_y = xlim[1] - xlim[0], ylim[1] - ylim[0]
    long_side_in = min(14.0, max(8.0, 0.07 * max(span_x, span_y))) if graph.grid is not None else 8.0
    if size_in is not None:  # --size: the map's long side, as asked
        long_side_in = size_in
    scale = long_side_in / max(span_x, span_y)
    if graph.grid is None and len(graph.nodes) <= MAX_LABELLED_NODES:
        # a label is about 0.6 em per character of 8 pt text, set off by ~14 pt from its node
        reach = max(n.x + (14 + 4.8 * len(n.id)) / (72 * scale) for n in graph.nodes.values())
        if reach > xlim[1]:
            xlim = (xlim[0], reach)
            span_x = xlim[1] - xlim[0]
            scale = long_side_in / max(span_x, span_y)
    w_in = max(3.5, span_x * scale)
    h_in = max(2.5, span_y * scale)
    unit_pt = 72.0 * min(w_in / span_x, h_in / span_y)
    return _Layout((w_in, h_in + TITLE_IN + CAPTION_IN), xlim, ylim, unit_pt)


def _waypoint_marker_unit(graph: Graph, layout: _Layout) -> float:
    """Marker scale for waypoint graphs: a fraction of the shortest lane, within sane bounds.

    Node spacing is arbitrary (metres, or abstract units), so a robot dot is sized from the
    shortest lane as drawn, and clamped so a huge map still shows robots and a tiny one does not
    draw balloons.
    """
    shortest = min((math.hypot(graph.nodes[e.target].x - graph.nodes[e.source].x,
                               graph.nodes[e.target].y - graph.nodes[e.source].y)
                    for e in graph.edges()), default=1.0) or 1.0
    return min(30.0, max(16.0, shortest * layout.unit_pt))


FLOOR_COLOUR = "#f4f4f0"
GRAPH_BACKGROUND = "#fbfbf8"


def _draw_map(ax: Any, graph: Graph, layout: _Layout) -> float:
    """Draw walls and floor (grids) or lanes and waypoints (graphs); return the marker unit in pt."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import ListedColormap
    import numpy as np

    ax.set_xlim(*layout.xlim)
    ax.set_ylim(*layout.ylim)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if graph.grid is not None:
        grid = graph.grid
        cells = np.zeros((grid.height, grid.width))
        for x, y in grid.blocked:
            cells[y, x] = 1.0
        ax.imshow(cells, cmap=ListedColormap([FLOOR_COLOUR, "#3b3f46"]), vmin=0, vmax=1,
                  origin="upper", extent=(-0.5, grid.width - 0.5, grid.height - 0.5, -0.5),
                  interpolation="nearest", zorder=0)
        if layout.unit_pt >= 6:  # faint cell borders help count cells; on big maps they are noise
            lines = [[(x - 0.5, -0.5), (x - 0.5, grid.height - 0.5)] for x in range(1, grid.width)]
            lines += [[(-0.5, y - 0.5), (grid.width - 0.5, y - 0.5)] for y in range(1, grid.height)]
            ax.add_collection(LineCollection(lines, colors="#d8d8d2", linewidths=0.4, zorder=1))
        for spine in ax.spines.values():
            spine.set_color("#3b3f46")
        return layout.unit_pt

    ax.set_facecolor(GRAPH_BACKGROUND)
    for spine in ax.spines.values():
        spine.set_color("#c8c8c0")
    nodes = graph.nodes
    unit = _waypoint_marker_unit(graph, layout)
    lanes, one_way = [], []
    for e in graph.edges():
        a, b = nodes[e.source], nodes[e.target]
        if graph.has_edge(e.target, e.source):
            if e.source < e.target:  # a two-way pair is one line
                lanes.append([(a.x, a.y), (b.x, b.y)])
        else:
            one_way.append((a, b))
            lanes.append([(a.x, a.y), (b.x, b.y)])
    ax.add_collection(LineCollection(lanes, colors="#a9adb4", linewidths=max(1.0, unit / 12), zorder=1,
                                     capstyle="round"))
    for a, b in one_way:  # an arrow head at the middle of the lane, pointing the allowed way
        mx, my = (a.x + b.x) / 2, (a.y + b.y) / 2
        dx, dy = (b.x - a.x), (b.y - a.y)
        ax.annotate("", xy=(mx + 0.05 * dx, my + 0.05 * dy), xytext=(mx - 0.05 * dx, my - 0.05 * dy),
                    arrowprops=dict(arrowstyle="-|>", color="#6b7079", lw=1.0,
                                    mutation_scale=max(8.0, unit * 0.6)), zorder=2)
    xs = [n.x for n in nodes.values()]
    ys = [n.y for n in nodes.values()]
    ax.scatter(xs, ys, s=(unit * 0.25) ** 2, c="#6b7079", zorder=2, linewidths=0)
    if len(nodes) <= MAX_LABELLED_NODES:
        for n in nodes.values():
            ax.annotate(n.id, (n.x, n.y), xytext=(unit * 0.45, unit * 0.45), textcoords="offset points",
                        fontsize=8, color="#555a63", zorder=3)
    return unit


def _trail_segments(track: RobotTrack, t: int, trail: int | None) -> list[list[Point]]:
    first = 0 if trail is None else max(0, t - trail)
    pts = track.positions[first:t + 1]
    return [[p, q] for p, q in zip(pts, pts[1:]) if p != q]


def _trail_alphas(track: RobotTrack, t: int, trail: int | None) -> list[float]:
    """Strength per drawn segment: newest strongest, fading to nothing (or to a floor for whole routes)."""
    first = 0 if trail is None else max(0, t - trail)
    span = (t - first) if trail is None else trail
    floor = FULL_TRAIL_MIN_ALPHA if trail is None else 0.0
    alphas = []
    for i in range(first, t):  # segment from step i to step i + 1
        if track.positions[i] == track.positions[i + 1]:
            continue
        age = t - (i + 1)  # 0 for the newest segment
        alphas.append(floor + (1.0 - floor) * (1.0 - age / max(1, span)) * 0.85)
    return alphas


def _faded(colour: Sequence[float], strength: float, background: Sequence[float]) -> tuple[float, ...]:
    """``colour`` mixed into ``background``: an opaque fade.

    Real transparency would darken every joint where two segments' round caps overlap, turning a
    trail into a string of beads; trails only run over free floor, so mixing with the floor
    colour looks the same without that artefact.
    """
    return tuple(background[i] + strength * (colour[i] - background[i]) for i in range(3)) + (1.0,)


def robot_labels(robots: Sequence[RobotTrack]) -> tuple[dict[str, str], bool]:
    """What is written on each robot's dot and beside its goal, and whether a legend must say who that is.

    Short ids (``"3"``, ``"r12"``) are written as they are.  Longer ones (``"robot-amr-017"``)
    would not fit a dot: every robot then gets a number, 1, 2, ... in the natural order of the
    ids (the order of the colours), and the legend beside the map pairs numbers with ids.
    Colours repeat after twenty robots; the labels never do.
    """
    if all(len(r.id) <= MAX_ID_LABEL for r in robots):
        return {r.id: r.id for r in robots}, False
    return {r.id: str(r.colour_index + 1) for r in robots}, True


def _legend_layout(count: int, map_height_in: float) -> tuple[int, int, float]:
    """Rows per column, columns and width (inches) of a legend of ``count`` entries beside the map."""
    shown = min(count, MAX_LEGEND_ROWS) + (1 if count > MAX_LEGEND_ROWS else 0)
    rows = max(1, int(map_height_in / LEGEND_ROW_IN))
    columns = -(-shown // rows)
    return rows, columns, columns * LEGEND_COLUMN_IN


def render_frames(graph: Graph, doc: Plan | dict[str, Any] | Scene, *, steps: Sequence[int] | None = None,
                  trail: int | None = DEFAULT_TRAIL, source: str = "plan",
                  dpi: float = 100.0, size_in: float | None = None) -> Iterator[tuple[int, "Figure"]]:
    """Yield ``(step, figure)`` for each step in ``steps`` (default: every step), on one figure.

    The map is drawn once; only robots, trails, labels and the title change from frame to frame,
    which is what keeps a 300-frame GIF of a big map quick.  The caller must use the figure before
    asking for the next frame (save it, grab it).  ``steps`` are absolute (as in the title,
    counted from the document's ``start_step``); ``trail=None`` draws whole routes.  ``size_in``:
    the map's long side in inches (default: from the map's size).

    Every robot has one colour for its dot, its trail and the square on its goal; its label is
    written on its dot and beside its goal for as long as it has not arrived there, so that a
    robot can be matched to its goal when colours repeat.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.colors import to_rgb
    from matplotlib.figure import Figure

    scene = doc if isinstance(doc, Scene) else build_scene(graph, doc, source)
    steps = list(range(scene.start_step, scene.last_step + 1)) if steps is None else list(steps)
    for s in steps:
        if not scene.start_step <= s <= scene.last_step:
            raise SceneError(f"{source}: step {s} is outside the document's steps "
                             f"{scene.start_step}..{scene.last_step}")

    robots = scene.robots
    layout = _layout(graph, size_in)
    map_w, fig_h = layout.figsize
    dot = max(4.0, _marker_unit(graph, layout) * 0.62)  # marker diameters in points
    label_of, numbered = robot_labels(robots)
    labelled = bool(robots) and dot >= MIN_LABELLED_DOT_PT
    legend_rows, _, legend_w = _legend_layout(len(robots), fig_h - TITLE_IN - CAPTION_IN) if labelled and numbered \
        else (0, 0, 0.0)
    fig_w = map_w + legend_w
    fig = Figure(figsize=(fig_w, fig_h), dpi=dpi)
    FigureCanvasAgg(fig)
    top = 1.0 - TITLE_IN / fig_h
    bottom = CAPTION_IN / fig_h
    ax = fig.add_axes((0.02 * map_w / fig_w, bottom, 0.96 * map_w / fig_w, top - bottom))
    unit = _draw_map(ax, graph, layout)

    background = to_rgb(FLOOR_COLOUR if graph.grid is not None else GRAPH_BACKGROUND)
    colours = robot_colours(len(robots))
    colour = [colours[r.colour_index] for r in robots]
    goal_size = max(5.0, unit * 0.78)

    trails = LineCollection([], linewidths=max(1.2, unit * 0.18), capstyle="round", joinstyle="round", zorder=4)
    ax.add_collection(trails)
    if robots:
        ax.scatter([r.goal[0] for r in robots], [r.goal[1] for r in robots], s=goal_size ** 2, marker="s",
                   facecolors="none", edgecolors=colour, linewidths=max(1.0, unit * 0.08), zorder=5)
    dots = ax.scatter([r.positions[0][0] for r in robots], [r.positions[0][1] for r in robots],
                      s=dot ** 2, c=colour if robots else None, edgecolors="#22252a",
                      linewidths=max(0.5, unit * 0.03), zorder=6)
    stuck = [r for r in robots if r.unplanned]
    if stuck:  # an unplanned robot never moves: a cross on its dot says so
        ax.scatter([r.positions[0][0] for r in stuck], [r.positions[0][1] for r in stuck],
                   s=(dot * 0.7) ** 2, marker="x", c="#22252a", linewidths=max(1.0, unit * 0.06), zorder=7)
    labels = []
    goal_labels = []
    if labelled:
        longest = max(len(label_of[r.id]) for r in robots)
        size = min(9.0, dot * 0.45) if longest <= 2 else min(7.0, dot * 0.32)
        for r, c in zip(robots, colour):
            text = label_of[r.id]
            # the goal's label sits at the square's upper right corner, in the robot's colour
            goal_labels.append((r, ax.annotate(text, r.goal, xytext=(goal_size * 0.5, goal_size * 0.5),
                                               textcoords="offset points", fontsize=max(6.0, size * 0.85),
                                               color=_readable(c),
                                               fontweight="bold", ha="left", va="bottom", zorder=8)))
            if r.unplanned:  # its cross says enough; a label on top of it would be a smudge
                continue
            light = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2] > 0.6
            labels.append((r, ax.text(*r.positions[0], text, ha="center", va="center", fontsize=size,
                                      color="#22252a" if light else "white", zorder=9, fontweight="bold")))
    if labelled and numbered:
        _draw_legend(fig, robots, label_of, colour, map_w=map_w, fig_w=fig_w, top=top, rows=legend_rows)
    title = ax.set_title("", fontsize=12, loc="center", pad=6)
    caption = [scene.planner or "plan", f"{len(robots)} robots"]
    if stuck:
        caption.append(f"{len(stuck)} unplanned (x)")
    caption.append("whole routes" if trail is None else f"trail {trail} steps")
    caption.append("square = goal, in its robot's colour")
    if labelled:
        caption.append("numbers: see the legend" if numbered else "labels: robot ids")
    fig.text(0.02 * map_w / fig_w, bottom * 0.35, "  ·  ".join(caption), fontsize=8, color="#555a63",
             ha="left", va="bottom")

    for s in steps:
        t = s - scene.start_step
        segments: list[list[Point]] = []
        seg_colours = []
        for r, c in zip(robots, colour):
            segs = _trail_segments(r, t, trail)
            segments += segs
            seg_colours += [_faded(c, a, background) for a in _trail_alphas(r, t, trail)]
        trails.set_segments(segments)
        trails.set_color(seg_colours)
        if robots:
            dots.set_offsets([r.positions[t] for r in robots])
        for r, label in labels:
            label.set_position(r.positions[t])
        for r, label in goal_labels:  # once a robot is home, its own label says whose goal it is
            label.set_visible(r.unplanned or r.positions[t] != r.goal)
        title.set_text(f"{graph.name}  —  step {s} / {scene.last_step}")
        yield s, fig


READABLE_LUMINANCE = 0.5


def _readable(colour: Sequence[float]) -> tuple[float, ...]:
    """``colour`` darkened just enough to read as text on the light floor (tab20's light shades are not)."""
    luminance = 0.299 * colour[0] + 0.587 * colour[1] + 0.114 * colour[2]
    factor = min(1.0, READABLE_LUMINANCE / luminance) if luminance > 0 else 1.0
    return tuple(factor * colour[i] for i in range(3)) + (1.0,)


def _marker_unit(graph: Graph, layout: _Layout) -> float:
    """The marker unit :func:`_draw_map` will use, known before the figure exists (for its size)."""
    return layout.unit_pt if graph.grid is not None else _waypoint_marker_unit(graph, layout)


def _draw_legend(fig: Any, robots: Sequence[RobotTrack], label_of: dict[str, str], colour: list, *,
                 map_w: float, fig_w: float, top: float, rows: int) -> None:
    """Number and id of each robot, in its colour, in columns to the right of the map."""
    ordered = sorted(zip(robots, colour), key=lambda rc: rc[0].colour_index)
    entries = [(f"{label_of[r.id]:>3}  {r.id}", c) for r, c in ordered[:MAX_LEGEND_ROWS]]
    if len(ordered) > MAX_LEGEND_ROWS:
        entries.append((f"... and {len(ordered) - MAX_LEGEND_ROWS} more", "#555a63"))
    fig_h = fig.get_figheight()
    for i, (text, c) in enumerate(entries):
        column, row = divmod(i, rows)
        x_in = map_w + column * LEGEND_COLUMN_IN
        y = top - (row + 0.5) * LEGEND_ROW_IN / fig_h
        fig.text(x_in / fig_w, y, text, fontsize=7.5, family="monospace", ha="left", va="center",
                 color=c if isinstance(c, str) else _readable(c))


def draw_still(graph: Graph, doc: Plan | dict[str, Any], out_path: str | Path, *, step: int | None = None,
               trail: int | None = None, source: str = "plan", dpi: float = DEFAULT_PNG_DPI,
               size_in: float | None = None) -> Path:
    """Write a PNG of one step (default: the last, when everyone has arrived).

    ``trail=None`` (the default) draws every robot's whole route up to that step: on the final
    state that is the plan at a glance.
    """
    scene = build_scene(graph, doc, source)
    step = scene.last_step if step is None else step
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    for _, fig in render_frames(graph, scene, steps=[step], trail=trail, source=source, dpi=dpi, size_in=size_in):
        fig.savefig(out_path, dpi=dpi, format="png")
    return out_path


def frame_steps(first: int, last: int, max_frames: int) -> list[int]:
    """At most ``max_frames`` steps from ``first`` to ``last``, evenly spread, both ends kept."""
    count = last - first + 1
    if count <= max_frames:
        return list(range(first, last + 1))
    if max_frames <= 1:
        return [last]
    return sorted({first + round(i * (count - 1) / (max_frames - 1)) for i in range(max_frames)})


def write_gif(graph: Graph, doc: Plan | dict[str, Any], out_path: str | Path, *, fps: float = DEFAULT_FPS,
              trail: int | None = DEFAULT_TRAIL, max_frames: int = DEFAULT_MAX_FRAMES, source: str = "plan",
              dpi: float = DEFAULT_GIF_DPI, size_in: float | None = None,
              on_frame: Callable[[int], None] | None = None) -> tuple[Path, int]:
    """Write an animated GIF over all steps (subsampled to ``max_frames``); return it and its frame count.

    ``on_frame(n)`` is called after the n-th frame is written (progress for a person waiting).
    The final state is held for about a second (identical frames, which Pillow merges into one
    longer frame), so a looping GIF does not jump straight back to the start.
    """
    from matplotlib.animation import PillowWriter

    scene = build_scene(graph, doc, source)
    steps = frame_steps(scene.start_step, scene.last_step, max_frames)
    hold = max(1, round(fps))
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    writer = PillowWriter(fps=fps)
    frames = render_frames(graph, scene, steps=steps, trail=trail, source=source, dpi=dpi, size_in=size_in)
    _, fig = next(frames)
    with writer.saving(fig, str(out_path), dpi):
        writer.grab_frame()
        for written, (_, fig) in enumerate(frames, start=2):
            writer.grab_frame()
            if on_frame is not None:
                on_frame(written)
        for _ in range(hold):
            writer.grab_frame()
    return out_path, len(steps)


def render_run_png(graph: Graph, doc: Plan | dict[str, Any], out_path: str | Path) -> Path:
    """The final state of a plan or run with every robot's whole route: for ``chronofleet demo``."""
    return draw_still(graph, doc, out_path, source=str(out_path))


# -- command line ------------------------------------------------------------------------------

def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("document", metavar="RUN_OR_PLAN",
                        help="plan file (chronofleet plan --out), recorded run (chronofleet swarm --record) "
                             "or timeline: .json or .msgpack")
    parser.add_argument("--map", required=True, metavar="MAP", help="the map the document was made on")
    parser.add_argument("--eight-connected", action="store_true",
                        help="grid maps: add diagonal moves (as when the plan was made)")
    parser.add_argument("--level", metavar="L", help="Open-RMF nav graphs: the level to load (default: the only one)")
    parser.add_argument("-o", "--out", required=True, metavar="OUT", help="OUT.png for a still, OUT.gif for an animation")
    parser.add_argument("--step", type=int, metavar="N", help=".png: the step to draw (default: the last)")
    parser.add_argument("--fps", type=_positive_float, metavar="F", default=DEFAULT_FPS,
                        help=f".gif: frames per second (default {DEFAULT_FPS:g})")
    parser.add_argument("--trail", type=_non_negative_int, metavar="K", default=None,
                        help=f"trail of the last K positions (default: {DEFAULT_TRAIL} in a .gif, "
                             "the whole route in a .png)")
    parser.add_argument("--max-frames", type=_positive_int, metavar="M", default=DEFAULT_MAX_FRAMES,
                        help=f".gif: at most this many frames, steps evenly subsampled (default {DEFAULT_MAX_FRAMES})")
    parser.add_argument("--size", type=_positive_float, metavar="INCHES", default=None,
                        help="the map's long side in inches (default: 8, up to 14 for big grids)")
    parser.add_argument("--dpi", type=_positive_float, metavar="DPI", default=None,
                        help=f"dots per inch (default {DEFAULT_PNG_DPI:g} for a .png, {DEFAULT_GIF_DPI:g} for a .gif)")


def run_from_args(args: argparse.Namespace) -> int:
    """``chronofleet render``: bad input is a :class:`SceneError` (or another named error), one line and exit 2."""
    from chronofleet.coordinator.live_audit import RUN_FORMAT
    from chronofleet.files.maps import load_map
    from chronofleet.files.plans import read_plan_document

    out = Path(args.out)
    kind = out.suffix.lower()
    if kind not in (".png", ".gif"):
        raise SceneError(f"-o {out}: the output must end in .png (a still) or .gif (an animation)")
    if kind == ".gif" and args.step is not None:
        raise SceneError("--step picks the step of a .png still; a .gif shows every step")
    document = Path(args.document)
    if not document.is_file():
        raise SceneError(f"no plan file {document}")
    graph = load_map(args.map, eight_connected=args.eight_connected, level=args.level)
    doc = read_plan_document(document)
    source = document.name
    if isinstance(doc, dict) and doc.get("format") == RUN_FORMAT:
        # a recorded run (``audit --live --record``): replay what the robots did
        if not isinstance(doc.get("executed"), dict):
            raise SceneError(f"{document}: the recorded run has no executed trajectories")
        doc = doc["executed"]
        source = f"{document.name} (executed)"
    if kind == ".png":
        draw_still(graph, doc, out, step=args.step, trail=args.trail, source=source,
                   dpi=args.dpi or DEFAULT_PNG_DPI, size_in=args.size)
        print(f"wrote {out}")
        return 0
    from chronofleet.coordinator.progress import ProgressReport, Snapshot

    trail = DEFAULT_TRAIL if args.trail is None else args.trail
    scene = build_scene(graph, doc, source)  # checked before the progress display starts
    total = len(frame_steps(scene.start_step, scene.last_step, args.max_frames))
    written = [0]
    with ProgressReport("frames", lambda: Snapshot(written[0], total, f"of {out.name}")):
        _, frames = write_gif(graph, doc, out, fps=args.fps, trail=trail, max_frames=args.max_frames,
                              source=source, dpi=args.dpi or DEFAULT_GIF_DPI, size_in=args.size,
                              on_frame=lambda n: written.__setitem__(0, n))
        written[0] = frames
    print(f"wrote {out} ({frames} frame{'s' if frames != 1 else ''} at {args.fps:g} fps)")
    return 0
