"""The docs' diagrams, generated from the code's own tables (docs/gen.py writes them into docs/figures/).

- ``keys.svg``: who publishes what. The processes are the identities of the access-control table
  (:meth:`services.ops.acl.SwarmSecurity.identities`, one robot, every world service, a gateway); an arrow is
  a key one of them publishes that another one's subscription matches (Zenoh's own key-expression
  intersection), so the picture is the ACL's, which the security tests hold to what the code declares.
- ``lockstep.svg``: one lockstep tick. The order of a robot's messages is the simulator's own
  (:meth:`services.sim.simulator.Simulator.state_messages`), the message types are
  :data:`schemas.messages.MESSAGE_TYPES`, the tick's fields :class:`schemas.messages.Tick`'s, the time-outs the
  settings' defaults.
- ``identities.svg``: the security model: every identity of the ACL table and what it may publish,
  subscribe, declare and watch.

Everything is written by hand as SVG text at fixed coordinates computed from those tables: no timestamp, no
random id, no plotting library, so the output is the same bytes on every machine (``python docs/gen.py
--check`` compares them). A table entry the layout does not know (a new process, a new key kind) raises here,
so the check fails until the diagram is updated; a label too long for its box raises too.
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from xml.sax.saxutils import escape

# --------------------------------------------------------------------------------------------- SVG helper

SANS = "DejaVu Sans, Verdana, Helvetica, Arial, sans-serif"
MONO = "DejaVu Sans Mono, Menlo, Consolas, monospace"
MONO_EM = 0.61  # advance of a monospace glyph [em] (DejaVu Sans Mono: 0.602), a little spare
SANS_EM = 0.56  # DejaVu Sans averages about 0.52 em over these labels (measured in chromium): a little spare

# one colour per key kind (schemas.keys.ROBOT_KINDS and the clock): a new kind needs its colour here
KIND_COLOURS = {
    "pose": "#7b4fa0",
    "obs": "#1f6fb4",
    "odom": "#2a8a2a",
    "cmd_vel": "#c62828",
    "belief": "#8a6d1f",
    "clock": "#d97a00",
}
TOKEN_COLOUR = "#666666"

STYLE = f"""
.bg {{ fill: #ffffff; }}
text {{ font-family: {SANS}; font-size: 12px; fill: #1d2330; }}
.h1 {{ font-size: 17px; font-weight: bold; }}
.sub {{ font-size: 12px; fill: #4a5366; }}
.name {{ font-size: 14px; font-weight: bold; }}
.mono {{ font-family: {MONO}; font-size: 11px; }}
.lbl {{ font-size: 11px; fill: #5a6375; }}
.note {{ font-size: 11px; font-style: italic; fill: #4a5366; }}
.small {{ font-size: 11px; }}
.key {{ font-family: {MONO}; font-size: 11px; paint-order: stroke; stroke: #ffffff; stroke-width: 3px; stroke-linejoin: round; }}
.box {{ fill: #f4f6fa; stroke: #56627a; stroke-width: 1.2; }}
.group {{ fill: #fbfbfd; stroke: #9aa3b5; stroke-width: 1; stroke-dasharray: 5 3; }}
.notebox {{ fill: #fffbe8; stroke: #c9b56a; stroke-width: 1; }}
.frame {{ fill: none; stroke: #8a93a6; stroke-width: 1.2; }}
.life {{ stroke: #9aa3b5; stroke-width: 1.2; stroke-dasharray: 6 4; }}
.rule {{ stroke: #d5d9e2; stroke-width: 1; }}
.shade {{ fill: #f4f6fa; }}
.head {{ fill: #e6eaf2; }}
""".strip("\n")


def _n(v: float) -> str:
    """A coordinate as short, stable text: integers bare, else one decimal."""
    r = round(float(v), 1)
    return str(int(r)) if r == int(r) else f"{r:.1f}"


def _width(text: str, size: float, mono: bool) -> float:
    return len(text) * size * (MONO_EM if mono else SANS_EM)


class Svg:
    """An SVG document built line by line (the order of the calls is the drawing order)."""

    def __init__(self, width: int, height: int, title: str, desc: str, colours: dict[str, str]) -> None:
        self.width, self.height = width, height
        self.title, self.desc = title, desc
        self.colours = colours
        self.items: list[str] = []

    def add(self, item: str) -> None:
        self.items.append(item)

    def open(self, **attrs: str) -> None:
        self.add(f"<g{_attrs(attrs)}>")

    def close(self) -> None:
        self.add("</g>")

    def rect(self, x: float, y: float, w: float, h: float, cls: str = "box", rx: float = 6) -> None:
        self.add(f'<rect class="{cls}" x="{_n(x)}" y="{_n(y)}" width="{_n(w)}" height="{_n(h)}" rx="{_n(rx)}"/>')

    def text(self, x: float, y: float, s: str, cls: str = "", anchor: str = "start", fill: str | None = None,
             limit: float | None = None) -> None:  # fmt: skip
        """One line of text; ``limit``: the width [px] it must fit in (ValueError otherwise: the layout needs a change)."""
        if limit is not None:
            mono = "mono" in cls or "key" in cls
            size = 14 if "name" in cls else (11 if any(c in cls for c in ("mono", "key", "lbl", "note", "small")) else 12)
            if _width(s, size, mono) > limit:
                raise ValueError(f"label {s!r} ({_width(s, size, mono):.0f} px) does not fit in {limit:.0f} px: widen its box")
        a = {"x": _n(x), "y": _n(y)}
        if cls:
            a["class"] = cls
        if anchor != "start":
            a["text-anchor"] = anchor
        if fill:
            a["style"] = f"fill: {fill}"
        self.add(f"<text{_attrs(a)}>{escape(s)}</text>")

    def pair(self, x: float, y: float, label: str, value: str, indent: float, limit: float) -> None:
        """A grey label and a monospace value on one line (the value at ``x + indent``)."""
        if label:
            self.text(x, y, label, "lbl")
        self.text(x + indent, y, value, "mono", limit=limit - indent)

    def line(self, x1: float, y1: float, x2: float, y2: float, colour: str, head: str | None = None,
             dashed: bool = False, width: float = 1.6) -> None:  # fmt: skip
        style = f"stroke: {colour}; stroke-width: {_n(width)}" + ("; stroke-dasharray: 5 3" if dashed else "")
        marker = f' marker-end="url(#head-{head})"' if head else ""
        self.add(f'<line x1="{_n(x1)}" y1="{_n(y1)}" x2="{_n(x2)}" y2="{_n(y2)}" style="{style}"{marker}/>')

    def dot(self, x: float, y: float, colour: str, r: float = 3.5) -> None:
        self.add(f'<circle cx="{_n(x)}" cy="{_n(y)}" r="{_n(r)}" style="fill: {colour}"/>')

    def note(self, x: float, y: float, w: float, lines: Sequence[str], cls: str = "small") -> float:
        """A yellow note box at (x, y), ``w`` wide, one text line per entry; returns its height."""
        h = 10 + 15 * len(lines)
        self.rect(x, y, w, h, "notebox", 4)
        for i, s in enumerate(lines):
            self.text(x + 8, y + 18 + 15 * i, s, cls, limit=w - 14)
        return h

    def render(self) -> str:
        defs = [
            f'<marker id="head-{name}" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="7" markerHeight="7" '
            f'orient="auto-start-reverse"><path d="M 0 0 L 10 5 L 0 10 z" style="fill: {colour}"/></marker>'
            for name, colour in self.colours.items()
        ]
        head = [
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{self.width}" height="{self.height}" '
            f'viewBox="0 0 {self.width} {self.height}" role="img" aria-labelledby="title desc">',
            f'<title id="title">{escape(self.title)}</title>',
            f'<desc id="desc">{escape(self.desc)}</desc>',
            "<style>",
            STYLE,
            "</style>",
            "<defs>",
            *defs,
            "</defs>",
            f'<rect class="bg" x="0" y="0" width="{self.width}" height="{self.height}"/>',
        ]
        return "\n".join([*head, *self.items, "</svg>"]) + "\n"


def _attrs(a: dict[str, str]) -> str:
    return "".join(f' {k.rstrip("_").replace("_", "-")}="{escape(str(v), {chr(34): "&quot;"})}"' for k, v in a.items())


def _wrap(text: str, width: int) -> list[str]:
    return textwrap.wrap(text, width, break_on_hyphens=False)


def _heads() -> dict[str, str]:
    return {**KIND_COLOURS, "token": TOKEN_COLOUR}


# --------------------------------------------------------------------------------------------- the tables

SYM_SWARM = "SWARM"  # the symbolic swarm and robot the key diagram is drawn for (valid names, replaced in labels)
SYM_ROBOT = "ROBOT"


def _symbolic(s: str) -> str:
    """A key or identity of the symbolic swarm, as the diagram writes it: relative to ``swarm/<swarm>/``."""
    return s.replace(f"swarm/{SYM_SWARM}/", "").replace(SYM_ROBOT, "<robot>")


def key_security():
    """The ACL table the key diagram is drawn from: one robot with an agent and a gateway, every world service."""
    from services.ops.acl import WORLD_SERVICES, SwarmSecurity

    return SwarmSecurity(SYM_SWARM, (SYM_ROBOT,), WORLD_SERVICES, (SYM_ROBOT,))


def process_of(identity: str) -> str:
    """The diagram's process of an ACL identity: ``agent`` and ``gateway`` for the robot's, else the service's name."""
    if identity == SYM_ROBOT:
        return "agent"
    if identity == f"gateway-{SYM_ROBOT}":
        return "gateway"
    return identity


def observers(ids) -> list:
    """The identities whose subscription takes every key of the swarm (the recorder, viewers, ``swarm status``)."""
    import zenoh

    from schemas.keys import Keys

    everything = zenoh.KeyExpr(Keys(SYM_SWARM).all())
    return [i for i in ids if any(zenoh.KeyExpr(s).includes(everything) for s in i.subscribe)]


OBSERVERS = "observers"


def key_edges() -> list[tuple[str, str, str]]:
    """(publisher, subscriber, kind) of every key a process publishes that another one's subscription matches;
    the observers (which take every key) are one subscriber, ``observers``, for the keys nobody else takes."""
    import zenoh

    from schemas.keys import Keys

    k = Keys(SYM_SWARM)
    ids = key_security().identities()
    watchers = observers(ids)
    edges: list[tuple[str, str, str]] = []
    for p in ids:
        for key in p.publish:
            kind = k.parse(key)[1]
            ke = zenoh.KeyExpr(key)
            takers = [s for s in ids if s is not p and s not in watchers and any(zenoh.KeyExpr(e).intersects(ke) for e in s.subscribe)]
            edges += [(process_of(p.name), process_of(s.name), kind) for s in takers]
            if not takers:
                edges.append((process_of(p.name), OBSERVERS, kind))
    return edges


# --------------------------------------------------------------------------------------------- keys.svg


@dataclass(frozen=True)
class Box:
    x: float
    y: float
    w: float
    h: float
    command: tuple[str, ...]  # how it runs: the command, and who starts it
    notes: tuple[str, ...] = ()

    @property
    def right(self) -> float:
        return self.x + self.w

    @property
    def bottom(self) -> float:
        return self.y + self.h


# The layout: where each process of the ACL table sits, and how it is started (services/launch/sim.py, lab.py).
PROCESS_BOXES = {
    "simulator": Box(260, 76, 220, 184, ("swarm simulator", "swarm sim: on the launcher"),
                     ("obs: with sensing on only", "(swarm lab: --sensing off)")),
    "tracker": Box(20, 310, 150, 106, ("swarm tracker", "swarm lab"), ("real robots' poses",)),
    "sense": Box(260, 310, 220, 106, ("swarm sense", "swarm lab")),
    "gateway": Box(260, 440, 220, 112, ("swarm gateway", "swarm lab: one per real robot"), ("obs only with --rab",)),
    "agent": Box(660, 76, 220, 476, ("swarm agent --robot <robot>", "one per robot: swarm sim, lab"),
                 ("filter + control law", "(agents/core: AgentCore.step)")),
    "recorder": Box(34, 644, 264, 92, ("swarm record, or --record",)),
    "viewer": Box(318, 644, 264, 92, ("swarm view, or --view",)),
    "status": Box(602, 644, 264, 92, ("swarm status",)),
}
OBSERVER_GROUP = Box(20, 612, 860, 134, ())


def _process_text(svg: Svg, name: str, box: Box, ident) -> None:
    x, y = box.x + 10, box.y + 20
    svg.text(x, y, name, "name", limit=box.w - 16)
    y += 17
    for c in box.command:
        svg.text(x, y, c, "mono", limit=box.w - 16)
        y += 14
    y += 3
    rows = [("subscribes", _symbolic(s)) for s in ident.subscribe] if process_of(ident.name) in ("recorder", "viewer", "status") else []
    rows += [("token", _symbolic(t)) for t in ident.tokens]
    rows += [("watches", _symbolic(w)) for w in ident.watch]
    last, indent = None, 70 if any(r[0] == "subscribes" for r in rows) else 54
    for label, value in rows:
        shown = label if label != last else ""
        if _width(value, 11, True) > box.w - 16 - indent:  # a narrow box: the value under its label
            if shown:
                svg.text(x, y, shown, "lbl")
                y += 14
            svg.text(x + 4, y, value, "mono", limit=box.w - 20)
        else:
            svg.pair(x, y, shown, value, indent, box.w - 16)
        last = label
        y += 14
    for n in box.notes:
        svg.text(x, y, n, "note", limit=box.w - 16)
        y += 14
    if y - 10 > box.bottom:
        raise ValueError(f"the text of {name} does not fit its box ({y - 10:.0f} > {box.bottom:.0f}): make it taller")


def keys_svg() -> str:
    from schemas.messages import MESSAGE_TYPES

    ids = key_security().identities()
    by_process = {process_of(i.name): i for i in ids}
    unknown = sorted(set(by_process) - set(PROCESS_BOXES))
    if unknown:
        raise KeyError(f"keys.svg has no place for process(es) {', '.join(unknown)}: add them to PROCESS_BOXES")
    missing = sorted(set(MESSAGE_TYPES) - set(KIND_COLOURS))
    if missing:
        raise KeyError(f"keys.svg has no colour for key kind(s) {', '.join(missing)}: add them to KIND_COLOURS")
    edges = key_edges()
    svg = Svg(900, 900, "Who publishes what: the processes of a swarm and their keys",
              "Processes as boxes, key expressions as arrows from publisher to subscriber, drawn from the access-control "
              "table of services.ops.acl; keys relative to swarm/<swarm>/.", _heads())  # fmt: skip
    svg.text(20, 30, "Who publishes what: a swarm's processes and their keys", "h1")
    svg.text(20, 50, "Arrows: a key one process publishes, another subscribes to (relative to swarm/<swarm>/). "
             "From services/ops/acl.py.", "sub", limit=860)  # fmt: skip

    # how to read it, in the free corner
    svg.note(20, 76, 220, ["<robot>: each robot's name;", "every robot has its own keys,", "its own agent, and a gateway",
                           "if it is a real one. No process", "but the simulator, sense and", "the tracker publishes another",
                           "robot's keys.", "token: its liveliness token;", "watches: the tokens it follows."])  # fmt: skip

    svg.rect(OBSERVER_GROUP.x, OBSERVER_GROUP.y, OBSERVER_GROUP.w, OBSERVER_GROUP.h, "group", 8)
    svg.text(OBSERVER_GROUP.x + 14, OBSERVER_GROUP.y + 20,
             "observers, read-only: every key above arrives here too (swarm/<swarm>/**); the viewer and status also "
             "watch every token", "small", limit=OBSERVER_GROUP.w - 20)  # fmt: skip
    for name, box in PROCESS_BOXES.items():
        if name not in by_process:
            raise KeyError(f"keys.svg places process {name}, which the ACL table no longer has")
        svg.open(id=f"process-{name}")
        svg.rect(box.x, box.y, box.w, box.h)
        _process_text(svg, name, box, by_process[name])
        svg.close()

    boxes = {**PROCESS_BOXES, OBSERVERS: OBSERVER_GROUP}
    pairs: dict[frozenset[str], list[tuple[str, str, str]]] = {}
    for e in edges:
        pairs.setdefault(frozenset(e[:2]), []).append(e)
    for group in pairs.values():
        # the arrows from the left (or upper) box first, each way in the table's order (sorted is stable)
        _arrows(svg, boxes, sorted(group, key=lambda e: (boxes[e[0]].x, boxes[e[0]].y) > (boxes[e[1]].x, boxes[e[1]].y)))

    # legend: each kind's colour and message type
    y = 776
    svg.text(20, y, "Key kinds and their messages (schemas.messages.MESSAGE_TYPES):", "small")
    y += 22
    for i, (kind, cls) in enumerate(MESSAGE_TYPES.items()):
        x = 20 + 145 * i
        svg.line(x, y - 4, x + 26, y - 4, KIND_COLOURS[kind], head=kind)
        svg.text(x + 32, y, kind, "mono")
        svg.text(x + 32, y + 14, cls.__name__, "lbl")
    y += 40
    for line in _wrap(
        "swarm sim starts the simulator (on its own session) and one agent per robot; swarm lab starts the tracker, a "
        "gateway per real robot, the simulator with --sensing off for the simulated ones, sense and an agent per robot; "
        "--record and --view add the recorder and the viewer. swarm replay republishes a recording's keys in place of "
        "their publishers.", 150):  # fmt: skip
        svg.text(20, y, line, "note")
        y += 15
    return svg.render()


def _arrows(svg: Svg, boxes: dict[str, Box], group: list[tuple[str, str, str]]) -> None:
    """The arrows between two boxes, side by side: horizontal when the boxes are side by side, else vertical."""
    n = len(group)
    pa, pb = boxes[group[0][0]], boxes[group[0][1]]
    if pa.right <= pb.x or pb.right <= pa.x:  # side by side: horizontal arrows over the boxes' common height
        top, bottom = max(pa.y, pb.y), min(pa.bottom, pb.bottom)
        left, right = (pa, pb) if pa.right <= pb.x else (pb, pa)
        gap = right.x - left.right
        for i, (src, dst, kind) in enumerate(group):
            y = top + (bottom - top) * (i + 1) / (n + 1)
            x1, x2 = (left.right, right.x - 2) if boxes[src] is left else (right.x, left.right + 2)
            svg.open(class_="arrow", data_from=src, data_to=dst, data_key=kind)
            svg.line(x1, y, x2, y, KIND_COLOURS[kind], head=kind)
            svg.text(left.right + gap / 2, y - 5, _kind_key(kind), "key", "middle", KIND_COLOURS[kind], gap - 8)
            svg.close()
    else:  # one above the other: vertical arrows over the boxes' common width
        lo, hi = max(pa.x, pb.x), min(pa.right, pb.right)
        upper, lower = (pa, pb) if pa.bottom <= pb.y else (pb, pa)
        for i, (src, dst, kind) in enumerate(group):
            x = lo + (hi - lo) * (i + 1) / (n + 1)
            y1, y2 = (upper.bottom, lower.y - 2) if boxes[src] is upper else (lower.y, upper.bottom + 2)
            svg.open(class_="arrow", data_from=src, data_to=dst, data_key=kind)
            svg.line(x, y1, x, y2, KIND_COLOURS[kind], head=kind)
            svg.text(x + 7, (upper.bottom + lower.y) / 2 + 4, _kind_key(kind), "key", fill=KIND_COLOURS[kind])
            svg.close()


def _kind_key(kind: str) -> str:
    """A kind's key as the diagram writes it (relative to swarm/<swarm>/)."""
    return "clock" if kind == "clock" else f"<robot>/{kind}"


# --------------------------------------------------------------------------------------------- lockstep.svg


def lockstep_order() -> list[str]:
    """The kinds the simulator publishes for one robot at a lockstep instant, in its publishing order."""
    from services.config.scenario import Scenario
    from services.sim.simulator import Simulator, SimulatorSettings

    sim = Simulator(None, SimulatorSettings(scenario=Scenario()))  # type: ignore[arg-type]  # no session: nothing is sent
    return [kind for i, kind, _ in sim.state_messages(sim.world.sense(sim.rng), 0) if i == 0]


LIFELINES = {"simulator": 140, "r0": 420, "r1": 615, OBSERVERS: 805}
LIFELINE_TITLES = {"simulator": "simulator", "r0": "agent r0", "r1": "agent r1", OBSERVERS: "recorder, viewer"}


def lockstep_svg() -> str:
    from agents.runtime import GATHER
    from agents.settings import AgentSettings
    from schemas.messages import MESSAGE_TYPES, Tick
    from services.config.settings import default
    from services.sim.simulator import SimulatorSettings

    tick_timeout, wait_agents = SimulatorSettings.tick_timeout, SimulatorSettings.wait_agents
    orphan, every = default(AgentSettings, "orphan_timeout"), default(AgentSettings, "belief_every")
    agents_take = agent_inputs()
    robots = ["r0", "r1"]
    top = 72
    svg = Svg(900, 0, "One lockstep tick", "The sequence of one lockstep step between the simulator and the agents, "
              "from services/sim/simulator.py and agents/runtime.py.", _heads())  # fmt: skip
    svg.text(20, 30, "One lockstep tick: the simulator steps when every agent has answered", "h1")
    svg.text(20, 50, "swarm sim's default clock; keys relative to swarm/<swarm>/; two robots shown, every one alike. "
             "From the code.", "sub", limit=860)  # fmt: skip
    L = LIFELINES

    def msg(y: float, src: str, dst: str, kind: str, label: str, dashed: bool = False) -> None:
        x1, x2 = L[src], L[dst]
        colour = KIND_COLOURS.get(kind, TOKEN_COLOUR)
        svg.open(class_="message", data_from=src, data_to=dst, data_key=kind)
        svg.line(x1, y, x2 + (-3 if x2 > x1 else 3), y, colour, head=kind if kind in KIND_COLOURS else "token", dashed=dashed)
        lx = min(x1, x2) + 8
        svg.text(lx, y - 5, label, "key", fill=colour, limit=abs(x2 - x1) - 12)
        svg.close()

    def broadcast(y: float, kind: str, label: str, to: Sequence[str], dashed: bool = False) -> None:
        colour = KIND_COLOURS.get(kind, TOKEN_COLOUR)
        far = max(to, key=lambda n: L[n])
        svg.open(class_="message", data_from="simulator", data_to=",".join(to), data_key=kind)
        svg.line(L["simulator"], y, L[far] - 3, y, colour, head=kind if kind in KIND_COLOURS else "token", dashed=dashed)
        for n in to:
            if n != far:
                svg.dot(L[n], y, colour)
        svg.text(L["simulator"] + 8, y - 5, label, "key", fill=colour, limit=L[far] - L["simulator"] - 12)
        svg.close()

    def tick_label(values: dict[str, str]) -> str:
        return "clock  Tick(" + ", ".join(f"{f}={values[f]}" if f in values else f for f in Tick.__struct_fields__) + ")"

    # start: tokens
    y = 132
    for r in robots:
        msg(y, r, "simulator", "alive", f"token {r}/alive/agent", dashed=True)
        y += 24
    broadcast(y, "alive", "token world/alive/simulator (the agents watch it)", robots, dashed=True)
    y += 14
    y += svg.note(20, y, 360, [f"waits up to wait_agents ({wait_agents:g} s) for every", "agent's token (declared after its subscribers)"])
    y += 18

    # the loop frame
    frame_top = y
    y += 30
    y += svg.note(20, y, 360, ["World.sense(): the readings of this instant;", "expected: the robots whose token is present"]) + 22
    for r in robots:
        for kind in lockstep_order():
            cls = MESSAGE_TYPES[kind]
            stamped = ", tick=n" if "tick" in cls.__struct_fields__ else ""
            dst = r if kind in agents_take else OBSERVERS
            msg(y, "simulator", dst, kind, f"{r}/{kind}  {cls.__name__}{stamped}")
            y += 24
    broadcast(y, "clock", tick_label({"seq": "n", "step": "n", "stop": "false"}), [*robots, OBSERVERS])
    y += 14
    h = 0.0
    for r in robots:
        h = svg.note(L[r] - 94, y, 188, ["tick n, its odom, its obs:", "AgentCore.step (predict,", "update, control law); the",
                                                 f"twist (and every {every} steps", "the belief) goes out"])
    y += h + 22
    for r in robots:
        msg(y, r, "simulator", "cmd_vel", f"{r}/cmd_vel  Twist, tick=n")
        y += 24
    for r in robots:
        msg(y, r, OBSERVERS, "belief", f"{r}/belief  Belief")
        y += 24
    y -= 10
    y += svg.note(20, y, 360, [f"every expected twist stamped n is in, or", f"tick_timeout ({tick_timeout:g} s) has passed: a missing twist",
                               "is counted, its robot stands still; a twist", "stamped otherwise is stale (counted, ignored)"]) + 8  # fmt: skip
    y += svg.note(20, y, 360, ["saturation, Euler step (Eq. 8): the world", "at step n + 1; the next tick"]) + 12
    frame_bottom = y
    svg.rect(10, frame_top, 880, frame_bottom - frame_top, "frame", 4)
    svg.rect(10, frame_top, 250, 20, "head", 0)
    svg.text(18, frame_top + 15, "loop: step n = 0, 1, ..., steps - 1", "small", limit=240)
    y += 28

    # the end
    for r in robots:
        msg(y, "simulator", OBSERVERS, "pose", f"{r}/pose  Pose: after the last step")
        y += 24
    broadcast(y, "clock", tick_label({"seq": "steps", "step": "steps", "stop": "true"}), [*robots, OBSERVERS])
    y += 14
    for r in robots:
        h = svg.note(L[r] - 94, y, 188, ["stop tick: a zero twist", "on cmd_vel, then exit 0"])
    life_end = y + h + 8
    y += h + 24
    for line in _wrap(
        f"An agent whose token goes is dropped: its robot stops for the rest of the run. An agent whose simulator's token "
        f"has been gone for orphan_timeout ({orphan:g} s) exits 1. A simulator that loses its route to the swarm (every token "
        f"gone at once) holds the tick and sends it again; an agent answers a repeated tick with the same twist. An agent "
        f"host (several robots in one process) steps a tick's ready robots together, waiting at most GATHER "
        f"({GATHER * 1e3:g} ms) for a late one.", 140):  # fmt: skip
        svg.text(20, y, line, "note")
        y += 15
    svg.height = int(y + 5)
    # the lifelines, under everything drawn after the titles
    body, svg.items = svg.items, svg.items[:2]
    for name, x in LIFELINES.items():
        svg.line(x, top + 36, x, life_end, "#9aa3b5", dashed=True, width=1.2)
        svg.rect(x - 72, top, 144, 36, "box", 5)
        svg.text(x, top + 23, LIFELINE_TITLES[name], "name", "middle", limit=136)
    svg.items += body[2:]
    return svg.render()


def agent_inputs() -> set[str]:
    """The kinds an agent subscribes to (the ACL's agent identity)."""
    from schemas.keys import Keys

    k = Keys(SYM_SWARM)
    agent = next(i for i in key_security().identities() if i.name == SYM_ROBOT)
    return {k.parse(s)[1] for s in agent.subscribe}


# --------------------------------------------------------------------------------------------- identities.svg

ID_SWARM = "S"
ID_ROBOTS = ("r0", "r1")
ID_GATEWAYS = ("r1",)  # r1 a real Khepera III, r0 simulated


def identity_security():
    """The ACL table the identities diagram is drawn from: swarm S, robots r0 and r1 (r1 real), every world service."""
    from services.ops.acl import WORLD_SERVICES, SwarmSecurity

    return SwarmSecurity(ID_SWARM, ID_ROBOTS, WORLD_SERVICES, ID_GATEWAYS)


def relative(key: str, swarm: str = ID_SWARM) -> str:
    """A key as the table writes it: relative to ``swarm/S/`` (``**``: every key of the swarm); others whole."""
    prefix = f"swarm/{swarm}/"
    return key[len(prefix):] if key.startswith(prefix) else key


def compact(keys: Sequence[str], robots: Sequence[str] = ID_ROBOTS, swarm: str = ID_SWARM) -> list[str]:
    """Keys written short: relative (see :func:`relative`), and one robot's or several robots' keys of one kind joined
    in braces: ``{r0,r1}/{pose,obs,odom}``. Brace expansion of the result gives back ``keys``' set."""
    singles: list[str | tuple[str, ...]] = []
    tails: dict[str, list[str]] = {}
    for key in keys:
        rel = relative(key, swarm)
        head, _, tail = rel.partition("/")
        if head in robots and tail:
            if tail not in tails:
                tails[tail] = []
                singles.append(("tail", tail))
            if head not in tails[tail]:
                tails[tail].append(head)
        elif rel not in singles:
            singles.append(rel)
    # one line per set of robots, its tails in first-seen order
    by_robots: dict[tuple[str, ...], list[str]] = {}
    order: list[str | tuple[str, ...]] = []
    for s in singles:
        if isinstance(s, tuple):
            rs = tuple(tails[s[1]])
            if rs not in by_robots:
                by_robots[rs] = []
                order.append(rs)
            by_robots[rs].append(s[1])
        else:
            order.append(s)
    out = []
    for s in order:
        if isinstance(s, tuple):
            rs, ts = s, by_robots[s]
            r = rs[0] if len(rs) == 1 else "{" + ",".join(rs) + "}"
            t = ts[0] if len(ts) == 1 else "{" + ",".join(ts) + "}"
            out.append(f"{r}/{t}")
        else:
            out.append(s)
    return out


ID_COLUMNS = (  # (title, Identity field(s), x, width)
    ("identity", (), 20, 190),
    ("publishes (put)", ("publish",), 210, 180),
    ("subscribes", ("subscribe",), 390, 165),
    ("liveliness token", ("tokens",), 555, 160),
    ("watches tokens", ("watch",), 715, 165),
)
CATEGORY = {"agent": "#1f6fb4", "gateway": "#d97a00", "service": "#2a8a2a", "read-only": "#6b6f7a"}


def _category(name: str) -> str:
    if name in ID_ROBOTS:
        return "agent"
    if name.startswith("gateway-"):
        return "gateway"
    return "read-only" if name in ("recorder", "viewer", "status") else "service"


def identities_svg() -> str:
    from services.ops import certs as C

    sec = identity_security()
    ids = sec.identities()
    rows: list[tuple[str, str, list[list[str]]]] = []
    for i in ids:
        cells = [compact([k for f in fields for k in getattr(i, f)]) for _, fields, _, _ in ID_COLUMNS[1:]]
        rows.append((i.name, i.what, cells))
    svg = Svg(900, 100, "The security model: identities and their rights",
              "Every identity of the access-control table of services.ops.acl (swarm S, robots r0 and r1, r1 with a gateway) "
              "and the keys it may publish, subscribe, declare and watch.", _heads())  # fmt: skip
    svg.text(20, 30, "The security model: who may do what (swarm secure-config)", "h1")
    svg.text(20, 50, f"Swarm {ID_SWARM}, robots {' and '.join(ID_ROBOTS)} ({', '.join(ID_GATEWAYS)} a real robot with a gateway), "
             "every service. Keys relative to swarm/S/. From services/ops/acl.py.", "sub", limit=860)  # fmt: skip
    y = 66
    svg.rect(20, y, 860, 24, "head", 0)
    for title, _, x, w in ID_COLUMNS:
        svg.text(x + 8, y + 16, title, "small", limit=w - 10)
    y += 24
    # the router: not an ACL subject, the one that enforces them
    router = [f"certificate CN {C.ROUTER}; listens on TLS only, mutual TLS (a client certificate signed by the CA),",
              "user/password dictionary; access_control: default deny, one subject per identity below, each",
              "matched on its certificate's CN AND its username (one name: the first column)"]  # fmt: skip
    h = 10 + 15 * len(router)
    svg.open(id="identity-router")
    svg.rect(20, y, 860, h, "shade", 0)
    svg.text(28, y + 19, C.ROUTER, "name")
    for j, line in enumerate(router):
        svg.text(ID_COLUMNS[1][2] + 8, y + 18 + 15 * j, line, "small", limit=860 - ID_COLUMNS[1][2])
    svg.close()
    y += h
    rules_top = y
    svg.line(20, y, 880, y, "#d5d9e2", width=1)
    for n, (name, what, cells) in enumerate(rows):
        what_lines = _wrap(what, 28)
        lines = max(1 + len(what_lines), *(len(c) for c in cells))
        h = 12 + 15 * lines
        svg.open(id=f"identity-{name}")
        if n % 2:
            svg.rect(20, y, 860, h, "shade", 0)
        x0 = ID_COLUMNS[0][2] + 8
        svg.text(x0, y + 19, name, "name", fill=CATEGORY[_category(name)], limit=ID_COLUMNS[0][3] - 10)
        for j, line in enumerate(what_lines):
            svg.text(x0, y + 34 + 15 * j, line, "lbl", limit=ID_COLUMNS[0][3] - 10)
        for (_, _, x, w), cell in zip(ID_COLUMNS[1:], cells):
            for j, key in enumerate(cell or ["-"]):
                svg.text(x + 8, y + 18 + 15 * j, key, "mono", limit=w - 10)
        svg.close()
        y += h
        svg.line(20, y, 880, y, "#d5d9e2", width=1)
    for _, _, x, _ in ID_COLUMNS[1:]:
        svg.line(x, 66, x, 90, "#d5d9e2", width=1)  # the header's, then the rows' (the router's row spans them)
        svg.line(x, rules_top, x, y, "#d5d9e2", width=1)
    y += 22
    x = 20
    for cat, colour in CATEGORY.items():
        svg.add(f'<rect x="{_n(x)}" y="{_n(y - 10)}" width="12" height="12" rx="2" style="fill: {colour}"/>')
        svg.text(x + 18, y, cat, "small")
        x += 30 + _width(cat, 12, False)
    y += 24
    for line in _wrap(
        "The router allows exactly these rules and denies the rest. A subscription comes with its egress rule (the data "
        "routed back to it), a watch with its token egress; a publisher is told of the subscriptions its keys match "
        "(declare_subscriber egress), or a Zenoh client sends nothing. An agent's and a gateway's rules name their own "
        "robot's keys only: r0's agent cannot reach r1's. Every wildcard (sense's */pose, the simulator's */alive/agent, "
        "the observers' **) is a subscription or a watch, never a publication. status reads every swarm on the router.", 145):  # fmt: skip
        svg.text(20, y, line, "note")
        y += 15
    svg.height = int(y + 10)
    return svg.render()


FIGURES: dict[str, Callable[[], str]] = {"keys.svg": keys_svg, "lockstep.svg": lockstep_svg, "identities.svg": identities_svg}
