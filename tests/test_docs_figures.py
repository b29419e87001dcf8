"""The docs' diagrams (docs/figures.py, written into docs/figures/ by docs/gen.py) are well-formed SVG, the same
bytes every time, and say what the code's tables say: every key kind and liveliness role of schemas.keys, every
identity of the ACL table with exactly its rights, the simulator's own publishing order and the tick's fields. A
key, role or identity added to the code without the diagram changing fails here (or in docs/figures.py itself,
which refuses what its layout does not place)."""

from __future__ import annotations

import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS))

import figures  # noqa: E402  (docs/figures.py)

from schemas.keys import ROBOT_KINDS, ROBOT_ROLES, WORLD_ROLES, Keys  # noqa: E402
from schemas.messages import MESSAGE_TYPES, Tick  # noqa: E402
from services.ops.acl import WORLD_SERVICES  # noqa: E402

NS = "{http://www.w3.org/2000/svg}"
NAMES = sorted(figures.FIGURES)


def _svg(name: str) -> ET.Element:
    return ET.fromstring(figures.FIGURES[name]())


def _texts(el: ET.Element) -> list[str]:
    return ["".join(t.itertext()) for t in el.iter(f"{NS}text")]


def _groups(root: ET.Element, cls: str) -> list[ET.Element]:
    return [g for g in root.iter(f"{NS}g") if g.get("class") == cls]


def expand(text: str) -> list[str]:
    """Brace expansion: ``{r0,r1}/{obs,odom}`` -> r0/obs, r0/odom, r1/obs, r1/odom."""
    m = re.search(r"\{([^{}]*)\}", text)
    if m is None:
        return [text]
    return [out for alt in m.group(1).split(",") for out in expand(text[: m.start()] + alt + text[m.end():])]


def test_the_figures_are_the_three_diagrams() -> None:
    assert NAMES == ["identities.svg", "keys.svg", "lockstep.svg"]


@pytest.mark.parametrize("name", NAMES)
def test_a_figure_is_well_formed_svg_the_same_bytes_every_time_and_committed(name: str) -> None:
    text = figures.FIGURES[name]()
    root = ET.fromstring(text)
    assert root.tag == f"{NS}svg"
    width, height = int(root.get("width")), int(root.get("height"))  # type: ignore[arg-type]
    assert 800 <= width <= 1000 and 300 <= height <= 1200
    assert root.find(f"{NS}title") is not None and root.find(f"{NS}desc") is not None
    assert figures.FIGURES[name]() == text  # deterministic
    committed = DOCS / "figures" / name
    ET.parse(committed)
    assert committed.read_text() == text, f"docs/figures/{name} is stale: run python docs/gen.py"
    # every element inside the canvas
    for el in root.iter():
        for attr in ("x", "x1", "x2", "cx"):
            if el.get(attr) is not None:
                assert 0 <= float(el.get(attr)) <= width, (name, el.tag, el.attrib)  # type: ignore[arg-type]
        for attr in ("y", "y1", "y2", "cy"):
            if el.get(attr) is not None:
                assert 0 <= float(el.get(attr)) <= height, (name, el.tag, el.attrib)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ keys.svg


def _independent_edges() -> set[tuple[str, str, str]]:
    """Who takes what, from the ACL table directly: (publisher, subscriber, kind); keys only the observers take
    go to "observers"."""
    k = Keys(figures.SYM_SWARM)
    ids = figures.key_security().identities()
    everything = zenoh.KeyExpr(k.all())
    watchers = {i.name for i in ids if any(zenoh.KeyExpr(s).includes(everything) for s in i.subscribe)}
    assert watchers == {"recorder", "viewer", "status"}
    out = set()
    for p in ids:
        for key in p.publish:
            takers = {s.name for s in ids if s.name != p.name and s.name not in watchers
                      and any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(key)) for e in s.subscribe)}  # fmt: skip
            for s in takers or {"observers"}:
                out.add((figures.process_of(p.name), figures.process_of(s), k.parse(key)[1]))
    return out


def test_keys_draws_every_process_key_and_role_of_the_tables() -> None:
    root = _svg("keys.svg")
    text = "\n".join(_texts(root))
    drawn = {(g.get("data-from"), g.get("data-to"), g.get("data-key")) for g in _groups(root, "arrow")}
    assert drawn == _independent_edges()
    # every kind of key, as an arrow and in the legend with its message type
    kinds = {kind for _, _, kind in drawn}
    assert kinds == set(ROBOT_KINDS) | {"clock"} == set(MESSAGE_TYPES)
    for kind, cls in MESSAGE_TYPES.items():
        assert kind in _texts(root) and cls.__name__ in _texts(root), kind
    # every liveliness role, as the token of the process that declares it
    for role in ROBOT_ROLES:
        assert f"<robot>/alive/{role}" in text, role
    for role in WORLD_ROLES:
        assert f"world/alive/{role}" in text, role
    # every identity of the table is a process box
    boxes = {g.get("id") for g in root.iter(f"{NS}g") if (g.get("id") or "").startswith("process-")}
    assert boxes == {f"process-{figures.process_of(i.name)}" for i in figures.key_security().identities()}
    # the core facts of the wire contract, as drawn
    assert ("agent", "simulator", "cmd_vel") in drawn and ("simulator", "agent", "clock") in drawn
    assert not any(dst == "agent" and kind == "pose" for _, dst, kind in drawn)  # agents never see poses


def test_keys_refuses_a_process_its_layout_does_not_place(monkeypatch: pytest.MonkeyPatch) -> None:
    boxes = dict(figures.PROCESS_BOXES)
    del boxes["sense"]
    monkeypatch.setattr(figures, "PROCESS_BOXES", boxes)
    with pytest.raises(KeyError, match="sense"):
        figures.keys_svg()


def test_keys_refuses_a_kind_without_a_colour(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(figures, "KIND_COLOURS", {k: v for k, v in figures.KIND_COLOURS.items() if k != "belief"})
    with pytest.raises(KeyError, match="belief"):
        figures.keys_svg()


# ------------------------------------------------------------------------------------------------ lockstep.svg


def test_lockstep_follows_the_simulators_order_and_names_the_ticks_fields() -> None:
    from services.config.scenario import Scenario
    from services.sim.simulator import Simulator, SimulatorSettings

    root = _svg("lockstep.svg")
    texts = _texts(root)
    text = "\n".join(texts)
    msgs = [(g.get("data-from"), g.get("data-to"), g.get("data-key")) for g in _groups(root, "message")]
    sim = Simulator(None, SimulatorSettings(scenario=Scenario()))  # type: ignore[arg-type]
    published = sim.state_messages(sim.world.sense(sim.rng), 0)
    order = [kind for i, kind, _ in published if i == 0]
    assert order == [kind for i, kind, _ in published if i == 1]  # every robot alike
    # per robot, the simulator's messages in its publishing order, then the tick to every agent
    sent = [kind for src, _, kind in msgs if src == "simulator" and kind != "alive"]
    assert sent[: 2 * len(order) + 1] == order * 2 + ["clock"]
    # each agent's answer goes to the simulator, stamped with the tick; the readings and odometry go to the agents
    for r in ("r0", "r1"):
        assert (r, "simulator", "cmd_vel") in msgs and f"{r}/cmd_vel  Twist, tick=n" in texts
        assert ("simulator", r, "obs") in msgs and ("simulator", r, "odom") in msgs
        assert (r, "simulator", "alive") in msgs  # its token, before the loop
    assert ("simulator", "observers", "pose") in msgs  # poses: never the agents'
    for kind in ("odom", "obs", "pose", "clock", "cmd_vel", "belief"):
        assert MESSAGE_TYPES[kind].__name__ in text, kind
    for field in Tick.__struct_fields__:
        assert re.search(rf"Tick\([^)]*\b{field}\b", text), field
    assert "stop=true" in text and "stop=false" in text
    assert f"tick_timeout ({SimulatorSettings.tick_timeout:g} s)" in text
    assert f"wait_agents ({SimulatorSettings.wait_agents:g} s)" in text


# ------------------------------------------------------------------------------------------------ identities.svg


def _cells(group: ET.Element) -> dict[str, list[str]]:
    """A row's monospace lines by column (each text's x is its column's x + 8)."""
    columns = {x + 8: title for title, _, x, _ in figures.ID_COLUMNS[1:]}
    out: dict[str, list[str]] = {t: [] for t in columns.values()}
    for t in group.iter(f"{NS}text"):
        if t.get("class") == "mono":
            out[columns[int(float(t.get("x")))]].append("".join(t.itertext()))  # type: ignore[arg-type]
    return out


def _absolute(key: str) -> str:
    return key if key.startswith("swarm/") else f"swarm/{figures.ID_SWARM}/{key}"


def test_identities_draws_every_identity_with_exactly_its_rights() -> None:
    root = _svg("identities.svg")
    rows = {g.get("id"): g for g in root.iter(f"{NS}g") if (g.get("id") or "").startswith("identity-")}
    ids = figures.identity_security().identities()
    assert set(rows) == {"identity-router"} | {f"identity-{i.name}" for i in ids}
    assert {i.name for i in ids} >= set(WORLD_SERVICES) | set(figures.ID_ROBOTS) | {f"gateway-{r}" for r in figures.ID_GATEWAYS}
    for i in ids:
        cells = _cells(rows[f"identity-{i.name}"])
        assert i.name in _texts(rows[f"identity-{i.name}"])
        for title, fields, _, _ in figures.ID_COLUMNS[1:]:
            want = {k for f in fields for k in getattr(i, f)}
            lines = [s for s in cells[title] if s != "-"]
            got = {_absolute(k) for s in lines for k in expand(s)}
            assert got == want, (i.name, title, lines)
            assert cells[title] != [] and (lines or not want)
    # every robot role and world role is somebody's token
    tokens = "\n".join(s for g in rows.values() for s in _cells(g)["liveliness token"])
    for role in (*ROBOT_ROLES, *WORLD_ROLES):
        assert f"/alive/{role}" in tokens, role


def test_what_the_figures_notes_say_of_the_table_holds() -> None:
    """keys.svg: only the simulator, sense and the tracker publish other robots' keys; identities.svg: an agent's and a
    gateway's rules name their own robot only, and no publication has a wildcard."""
    k = Keys(figures.ID_SWARM)
    for i in figures.identity_security().identities():
        robots = {k.parse(key)[0] for key in i.publish}
        if i.name not in ("simulator", "sense", "tracker"):
            assert len(robots) <= 1, i.name
        assert not any("*" in key for key in i.publish), i.name
        own = i.name.removeprefix("gateway-")
        if own in figures.ID_ROBOTS:
            everything = (*i.publish, *i.subscribe, *i.receive, *i.tokens, *i.watch, *i.see)
            assert {k.parse(key)[0] for key in everything} <= {own, None, "world"}, i.name


@pytest.mark.parametrize(
    "keys",
    [
        ["swarm/S/r0/cmd_vel", "swarm/S/r0/belief"],
        ["swarm/S/r0/pose", "swarm/S/r0/obs", "swarm/S/r1/pose", "swarm/S/r1/obs", "swarm/S/clock"],
        ["swarm/S/r1/obs", "swarm/S/r0/obs", "swarm/S/r0/odom"],
        ["swarm/S/**", "swarm/*/**", "swarm/S/*/alive/agent", "swarm/S/world/alive/simulator"],
        ["swarm/S/r0/alive/agent", "swarm/S/r1/alive/agent", "swarm/S/r0/alive/agent"],
        [],
    ],
)
def test_compact_keys_expand_back_to_the_same_keys(keys: list[str]) -> None:
    lines = figures.compact(keys)
    assert {_absolute(k) for s in lines for k in expand(s)} == set(keys)
    assert len(lines) <= len(set(keys))
