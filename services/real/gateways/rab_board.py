"""A robot's range-and-bearing board (the EPFL board of the paper) on its serial line over TCP -> the robot's ``obs``.

The board's toolbox program prints every robot it saw in one 50 ms cycle at once, so one ``recv()``
batch is about one cycle: each batch's readings of the board ids in ``ids`` become one ``RangeBearing``
on the robot's ``obs``, stamped with the wall time the batch arrived. Readings of ids not in ``ids``
(``unknown_ids``) or mapped to the robot itself (``own_ids``: one map shared by the swarm's gateways
lists every robot) are counted and dropped; so are the parser's malformed lines. A protocol
(:class:`~services.real.protocols.rab.RabParser`) on a link (:class:`~services.real.links.tcp.Link`).
"""

from __future__ import annotations

import logging
import threading

from schemas.codec import Publication
from schemas.keys import check_name
from schemas.messages import Reading
from services.config.settings import Endpoint, Settings
from services.real.links.tcp import Connection, Link
from services.real.protocols.rab import MAX_ID, RabParser

log = logging.getLogger("swarm.gateway")
COUNTERS = ("obs", "unknown_ids", "own_ids")  # besides the link's and the parser's; reported with the prefix rab_


class BoardSettings(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The board's endpoint (its serial line over TCP, HOST:PORT) and its ids' robot names (board id 0..31 -> robot)."""

    endpoint: Endpoint
    ids: dict[int, str]

    def __post_init__(self) -> None:
        if not self.ids:
            raise ValueError("the range-and-bearing board needs its ids' robot names (--rab-ids 3=r1,4=r2)")
        names = list(self.ids.values())
        for board_id, name in self.ids.items():
            if not 0 <= board_id <= MAX_ID:
                raise ValueError(f"board ids are 0..{MAX_ID}, not {board_id}")
            check_name(name, "robot")
            if names.count(name) > 1:
                raise ValueError(f"robot {name} has two board ids: give each robot one")


class Board:
    """The board link of ``robot``'s gateway: :meth:`run` (a thread) until ``stop``."""

    def __init__(self, robot: str, s: BoardSettings, obs: Publication, status_every: float) -> None:
        self.robot = robot
        self.s = s
        self.obs = obs
        self.parser = RabParser()
        self.stats = {k: 0 for k in COUNTERS}
        self.status_every = status_every
        self.link: Link | None = None

    def counters(self) -> dict[str, int]:
        """The board's counters, its link's and its parser's, prefixed ``rab_``."""
        link = self.link.stats if self.link is not None else {"reconnects": 0, "links_lost": 0}
        return {f"rab_{k}": v for k, v in {**link, **self.stats, **self.parser.stats}.items()}

    def run(self, stop: threading.Event) -> None:
        host, _, port = self.s.endpoint.rpartition(":")
        self.link = Link(host, int(port), f"{self.robot}: range-and-bearing board", stop,
                         lambda: log.info("%s: gateway rab status: %s", self.robot, self.counters()), self.status_every)  # fmt: skip

        def use(conn: Connection) -> None:
            conn.stream(self.publish)  # the board prints only when it sees a robot: silence is normal

        # a line cut off by the disconnect is dropped, never glued to the next connection's
        self.link.run(use, lost=self.parser.reset)

    def publish(self, data: bytes, t: float) -> None:
        """One ``recv()`` batch, arrived at ``t`` [s, Unix time] -> at most one ``RangeBearing`` on the robot's ``obs``."""
        readings: list[Reading] = []
        for r in self.parser.feed(data):
            neighbor = self.s.ids.get(r.id)
            if neighbor is None:
                self.stats["unknown_ids"] += 1
            elif neighbor == self.robot:
                self.stats["own_ids"] += 1
            else:
                readings.append(Reading(neighbor=neighbor, t=t, range=r.range, bearing=r.bearing))
        if readings:  # in real time an empty message says nothing: none is sent
            self.obs.send(robot=self.robot, t=t, readings=readings)
            self.stats["obs"] += 1
