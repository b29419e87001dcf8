"""The simulator's tick at 64 and 256 robots, piece by piece, beside what a batched wire format would cost.

Per lockstep tick the simulator senses, then publishes 3 messages per robot (``odom``, ``obs``, ``pose``)
and the tick. This measures, on the same swarm as ``bench/agent_host.py`` (jittered 1 m grid, range
graph 1.6 m) and interleaved in the same run:

- ``sense``: the world's readings for the tick (numpy);
- ``build``: the messages as Structs (each validated on construction: finite numbers, angles);
- ``encode``: msgpack;
- ``publish``: :meth:`Simulator._publish_state` whole on a real session (a peer of an embedded router, as
  in ``swarm sim``) while another process subscribes to every robot's ``odom`` and ``obs`` (as the agent
  hosts do), so every put is delivered; wall and CPU time;
- ``one put``: the same bytes as one payload per tick (what a per-tick batch key would cost: the wire
  contract does not have one; this is the figure that says whether one would pay).

    python bench/simulator.py [--robots 64,256] [--ticks 200]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bus import realtime_scenario  # noqa: E402  (the swarm of the agent-host and real-time figures)

from schemas.codec import CODECS  # noqa: E402
from services.config.runtime import free_tcp_port  # noqa: E402
from services.config.zenoh_config import ZenohOptions, make_config  # noqa: E402
from services.sim.simulator import Simulator, SimulatorSettings  # noqa: E402

SWARM = "bench"
SUBSCRIBER = """
import sys, zenoh
from services.config.zenoh_config import ZenohOptions, make_config
got = [0]
with zenoh.open(make_config(ZenohOptions(mode="client", connect=(sys.argv[1],)))) as s:
    for key in ("swarm/{swarm}/*/odom", "swarm/{swarm}/*/obs", "bench/batch"):
        s.declare_subscriber(key, lambda sample: got.__setitem__(0, got[0] + 1))
    s.liveliness().declare_token("bench/alive/subscriber")
    sys.stdin.read()  # until the parent closes it
print(got[0], flush=True)
""".replace("{swarm}", SWARM)


def measure(n: int, ticks: int) -> dict[str, list[float]]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    t: dict[str, list[float]] = {k: [] for k in ("sense", "build", "encode", "publish", "publish_cpu", "one_put", "one_put_cpu")}
    with zenoh.open(make_config(ZenohOptions(mode="router", listen=(endpoint,)))):
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            with zenoh.open(make_config(ZenohOptions(mode="peer", connect=(endpoint,)))) as s:
                deadline = time.monotonic() + 60
                while not list(s.liveliness().get("bench/alive/subscriber")) and time.monotonic() < deadline:
                    time.sleep(0.05)
                batch = s.declare_publisher("bench/batch", congestion_control=zenoh.CongestionControl.BLOCK)
                with Simulator(s, SimulatorSettings(scenario=realtime_scenario(n), swarm=SWARM)) as sim:
                    time.sleep(0.5)  # the subscriber's interest reaches the publishers
                    for k in range(ticks):
                        c0 = time.perf_counter()
                        obs = sim.world.sense(sim.rng)
                        c1 = time.perf_counter()
                        msgs = sim.state_messages(obs, k)  # the simulator's own (their seqs run ahead: no receiver checks here)
                        c2 = time.perf_counter()
                        payloads = [CODECS[kind].encode(m) for _, kind, m in msgs]
                        c3 = time.perf_counter()
                        p0 = time.process_time()
                        sim._publish_state(obs, k)
                        c4, p1 = time.perf_counter(), time.process_time()
                        batch.put(b"".join(payloads))
                        c5, p2 = time.perf_counter(), time.process_time()
                        for key, v in (("sense", c1 - c0), ("build", c2 - c1), ("encode", c3 - c2), ("publish", c4 - c3),
                                       ("publish_cpu", p1 - p0), ("one_put", c5 - c4), ("one_put_cpu", p2 - p1)):  # fmt: skip
                            t[key].append(v)
                        sim.world.step(np.zeros(n), np.zeros(n))
                        time.sleep(0.01)  # the subscriber drains between ticks, as the hosts' step does
                batch.undeclare()
        finally:
            sub.stdin.close()  # type: ignore[union-attr]
            received = int((sub.stdout.read() or "0").strip() or 0)  # type: ignore[union-attr]
            sub.wait(timeout=20)
    t["received"] = [received]
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default="64,256", help="swarm sizes (default 64,256)")
    ap.add_argument("--ticks", type=int, default=200, help="ticks per size (default 200)")
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, python {sys.version.split()[0]}, numpy {np.__version__}, eclipse-zenoh {version('eclipse-zenoh')}; "
          f"{args.ticks} ticks per size, medians", flush=True)  # fmt: skip
    for n in (int(x) for x in args.robots.split(",")):
        t = measure(n, args.ticks)
        med = {k: 1e3 * float(np.median(v)) for k, v in t.items() if k != "received"}
        puts = 3 * n
        expected = args.ticks * (2 * n + 1)
        print(f"{n} robots ({puts} messages + 1 tick per step; subscriber received {t['received'][0]} of {expected} odom/obs/batch):")
        print(f"  sense {med['sense']:.2f} ms; build (validated Structs) {med['build']:.2f} ms = {1e3 * med['build'] / puts:.1f} us per message; "
              f"encode {med['encode']:.2f} ms = {1e3 * med['encode'] / puts:.2f} us per message")  # fmt: skip
        print(f"  _publish_state (build + encode + {puts} puts) {med['publish']:.2f} ms wall, {med['publish_cpu']:.2f} ms CPU "
              f"-> puts alone ~{med['publish_cpu'] - med['build'] - med['encode']:.2f} ms CPU = "
              f"{1e3 * (med['publish_cpu'] - med['build'] - med['encode']) / puts:.1f} us per put")  # fmt: skip
        puts_cpu = med["publish_cpu"] - med["build"] - med["encode"]
        batch = med["build"] + med["encode"] + med["one_put_cpu"]  # a batch message is still built and encoded
        print(f"  the same bytes as one put per tick: {med['one_put']:.3f} ms wall, {med['one_put_cpu']:.3f} ms CPU "
              f"({puts_cpu / max(med['one_put_cpu'], 1e-9):.0f}x less CPU than the {puts} puts); with building and encoding, "
              f"a batched tick ~{batch:.2f} ms CPU against {med['publish_cpu']:.2f} ms ({med['publish_cpu'] / max(batch, 1e-9):.1f}x)", flush=True)


if __name__ == "__main__":
    main()
