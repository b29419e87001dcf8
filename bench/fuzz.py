"""Bus fuzz at rate: garbage on every key kind of a live swarm, and what each process counted of it.

A real-time ``swarm sim`` (4 robots, Bayesian, recorded) runs on its embedded router, ``swarm view`` beside it; once
every agent is up, a fuzzer session of its own sends ``--rate`` payloads per second (default 5 000) for
``--seconds`` (default 60) round-robin over every robot's ``obs``, ``odom``, ``cmd_vel``, ``belief`` and
``pose`` and the swarm's ``clock``, reliable and blocking (so that what is sent is what arrives), each one
a payload no decoder may take, drawn by a seeded generator (a pool of up to 40 000, drawn before the clock
starts, sent in turn) from six kinds:

- ``garbage``: random bytes (1-64) whose first byte is no msgpack map;
- ``truncated``: a valid message of the key's kind cut short (0 .. n-1 bytes);
- ``oversized``: a valid message whose ``robot`` (the clock's ``t``) is a 20 kB string (100 times a real message);
- ``wrong-type``: a valid message with one number field a string, a list, a map or nil;
- ``non-finite``: a valid message with one number field NaN or +-inf;
- ``wrong-kind``: a valid message of another kind that lacks this kind's fields;

and, beside them, liveliness spam: a token ``swarm/<swarm>/fuzzN/alive/agent`` declared and undeclared
every 5 ms. Meanwhile ``--clients`` WebSocket clients (default 50) open the viewer's ``/ws`` and never read.

Checked (exit 1 on any failure): every process of the run alive until the end; each counter equals what was
sent to it (the simulator: every ``cmd_vel``; each agent: its ``obs`` and ``odom``; the recorder: every
data key); the run completes and converges (final RMSE below 0.2 m); ``swarm view``'s memory bounded (at the
end of the fuzz within 16 MiB of its value at a third of it: a plateau, not a leak).

Also a failure: Zenoh closing the fuzzer's own link (the router took nothing from it within the blocking
put's timeout), which loses what its queue held; the fuzzer waits for the link before it sends again.

    python bench/fuzz.py [--rate 5000] [--seconds 60] [--clients 50] [--seed 0] [--out bench/results/fuzz]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import msgspec  # noqa: E402
import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from schemas.keys import Keys  # noqa: E402
from schemas.messages import Belief, NeighborBelief, Odometry, Pose, RangeBearing, Reading, Tick, Twist  # noqa: E402
from services.config.runtime import free_tcp_port  # noqa: E402
from services.config.zenoh_config import ZenohOptions, connected, make_config  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import cpu_model, proc_table, rss, swarm_command, tree  # noqa: E402  (bench/procs.py)

SWARM = [sys.executable, "-m", "services.cli"]
KINDS = ("obs", "odom", "cmd_vel", "belief", "pose", "clock")
FUZZ = ("garbage", "truncated", "oversized", "wrong-type", "non-finite", "wrong-kind")
NOT_MAP = bytes(b for b in range(256) if not (0x80 <= b <= 0x8F or b in (0xDE, 0xDF)))  # first bytes that are no msgpack map
MEMORY_BOUND = 16 << 20  # [bytes] swarm view may grow by from a third of the fuzz to its end (a plateau, not a leak)
_enc = msgspec.msgpack.Encoder()


def valid(kind: str, robot: str) -> dict:
    """A valid message of ``kind`` for ``robot``, as builtins (to be spoilt)."""
    msg: msgspec.Struct
    if kind == "obs":
        msg = RangeBearing(robot=robot, t=1.0, seq=1, readings=[Reading(neighbor="r1", t=1.0, range=0.5, bearing=0.1)])
    elif kind == "odom":
        msg = Odometry(robot=robot, t=1.0, seq=1, u=0.01, omega=0.0, x=0.0, y=0.0, theta=0.0)
    elif kind == "cmd_vel":
        msg = Twist(robot=robot, t=1.0, seq=1, u=0.01, omega=0.0)
    elif kind == "belief":
        msg = Belief(robot=robot, t=1.0, seq=1, neighbors=[NeighborBelief(neighbor="r1", x=0.5, y=0.0, cov_xx=0.1, cov_xy=0.0, cov_yy=0.1, ess=100.0)])
    elif kind == "pose":
        msg = Pose(robot=robot, t=1.0, seq=1, x=0.0, y=0.0, theta=0.0)
    else:
        msg = Tick(t=1.0, seq=1, step=1, dt=0.064)
    return msgspec.to_builtins(msg)


NUMBER_FIELDS = {"obs": ["t"], "odom": ["u", "omega", "x", "y", "theta"], "cmd_vel": ["u", "omega"], "belief": ["t"],
                 "pose": ["x", "y", "theta"], "clock": ["t", "dt"]}  # fmt: skip


def spoilt(kind: str, robot: str, how: str, rng: np.random.Generator) -> bytes:
    """A payload for ``kind``'s key that no decoder of that kind may take (see the module docstring)."""
    if how == "garbage":
        n = int(rng.integers(1, 65))
        body = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        return bytes([NOT_MAP[int(rng.integers(len(NOT_MAP)))]]) + body[1:]
    m = valid(kind, robot)
    if how == "truncated":
        data = _enc.encode(m)
        return data[: int(rng.integers(0, len(data)))]
    if how == "oversized":
        m["robot" if kind != "clock" else "t"] = "r" * 20_000
        return _enc.encode(m)
    field = NUMBER_FIELDS[kind][int(rng.integers(len(NUMBER_FIELDS[kind])))]
    if how == "wrong-type":
        m[field] = ["1.0", [1.0], {"x": 1.0}, None][int(rng.integers(4))]
        return _enc.encode(m)
    if how == "non-finite":
        m[field] = [math.nan, math.inf, -math.inf][int(rng.integers(3))]
        return _enc.encode(m)
    return _enc.encode(valid("clock", robot) if kind != "clock" else valid("pose", robot))  # wrong-kind




def descendants(pid: int) -> dict[int, str]:
    """pid -> command of ``pid`` and every process below it."""
    table = proc_table()
    out = {}
    for p in tree([pid], table):
        args = table[p][2]
        cmd = swarm_command(args)
        if cmd == "agent" and "--robot" in args:
            cmd += " " + args[args.index("--robot") + 1]
        out[p] = cmd
    return out


def silent_client(port: int) -> socket.socket:
    """A WebSocket client of the viewer's ``/ws`` that completes the handshake and then never reads."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.sendall(b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")  # fmt: skip
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=5000.0, help="payloads per second (default 5000)")
    ap.add_argument("--seconds", type=float, default=60.0, help="of fuzzing (default 60)")
    ap.add_argument("--clients", type=int, default=50, help="WebSocket clients that never read (default 50)")
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-token-spam", action="store_true", help="leave out the liveliness spam (to tell its effect from the payloads')")
    ap.add_argument("--token-role", default="agent", help="the spam's tokens are swarm/<swarm>/fuzzN/alive/ROLE (default agent: what the simulator watches)")
    ap.add_argument("--how", choices=FUZZ, action="append", help="only this kind of garbage (repeatable; default: all six)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "fuzz")
    a = ap.parse_args()
    hows = tuple(a.how or FUZZ)
    rng = np.random.default_rng(a.seed)
    work = Path(tempfile.mkdtemp(prefix="swarm-fuzz-"))
    port, view_port = free_tcp_port(), free_tcp_port()
    swarm = f"fuzz{os.getpid()}"
    keys = Keys(swarm)
    robots = [f"r{i}" for i in range(a.robots)]
    duration = a.seconds + 60.0  # the run goes on for a while after the fuzz: it must converge
    log = open(work / "sim.log", "w")
    sim = subprocess.Popen([*SWARM, "sim", "--realtime", "--robots", str(a.robots), "--duration", f"{duration:g}", "--swarm", swarm,
                            "--listen", f"tcp/127.0.0.1:{port}", "--record", str(work / "fuzz.mcap"),
                            "--out", str(work / "sim"), "--quiet", "--log-level", "info"], stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
    view_log = open(work / "view.log", "w")
    view: subprocess.Popen | None = None
    sent: Counter[str] = Counter()  # key kind/robot -> payloads
    by_how: Counter[str] = Counter()
    tokens = 0
    clients: list[socket.socket] = []
    lines: list[str] = []
    failures: list[str] = []
    try:
        deadline = time.monotonic() + 120
        while "agents are up" not in (work / "sim.log").read_text(errors="replace"):
            if sim.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"swarm sim did not come up:\n{(work / 'sim.log').read_text()[-3000:]}")
            time.sleep(0.2)
        # the viewer once the router is up (a client session does not wait for a router that is not there yet)
        view = subprocess.Popen([*SWARM, "view", "--swarm", swarm, "--http", f"127.0.0.1:{view_port}", "--connect", f"tcp/127.0.0.1:{port}",
                                 "--mode", "client"], stdout=view_log, stderr=subprocess.STDOUT)  # fmt: skip
        while True:
            try:
                socket.create_connection(("127.0.0.1", view_port), timeout=1).close()
                break
            except OSError:
                if view.poll() is not None or time.monotonic() > deadline + 60:
                    raise RuntimeError(f"swarm view did not come up:\n{(work / 'view.log').read_text()[-3000:]}") from None
                time.sleep(0.2)
        procs = descendants(sim.pid) | {view.pid: "view"}
        launcher_rss0 = rss(view.pid) or 0
        sess = zenoh.open(make_config(ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))))
        targets = [(kind, r) for r in robots for kind in KINDS if kind != "clock"] + [("clock", None)]
        pubs = {(kind, r): sess.declare_publisher(keys.clock() if kind == "clock" else getattr(keys, kind)(r),
                                                  congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
                for kind, r in targets}  # fmt: skip
        stop = threading.Event()

        def spam() -> None:
            nonlocal tokens
            live = sess.liveliness()
            while not stop.is_set():
                tok = live.declare_token(f"swarm/{swarm}/fuzz{tokens}/alive/{a.token_role}")
                tokens += 1
                time.sleep(0.005)
                tok.undeclare()

        spammer = threading.Thread(target=spam, daemon=True)
        if not a.no_token_spam:
            spammer.start()
        for _ in range(a.clients):
            clients.append(silent_client(view_port))
        print(f"swarm up; fuzzing {a.rate:g} payloads/s for {a.seconds:g} s, {a.clients} silent viewer clients", flush=True)
        # drawn before the clock starts (the same seeded draws): sending, not drawing, is what is measured at rate
        pool = []
        for i in range(min(int(a.rate * a.seconds), 40_000)):
            kind, r = targets[i % len(targets)]
            how = hows[int(rng.integers(len(hows)))]
            pool.append((pubs[(kind, r)], f"{kind}/{r}", how, spoilt(kind, r or "r0", how, rng)))
        t0 = time.monotonic()
        n = 0
        batch = 50
        next_report = t0 + 10
        rss_third = 0
        link_losses, paused = 0, 0.0
        while (now := time.monotonic()) < t0 + a.seconds:
            if not connected(sess):
                # Zenoh closed this session's link (the router took nothing within the blocking put's timeout): a put
                # now would go nowhere, uncounted by anyone; wait for the link, and say how often and how long
                link_losses += 1
                lost_at = time.monotonic()
                while not connected(sess) and time.monotonic() < t0 + a.seconds:
                    time.sleep(0.01)
                paused += time.monotonic() - lost_at
                print(f"  {lost_at - t0:4.0f} s: the fuzzer's link to the router was closed; back after {time.monotonic() - lost_at:.1f} s", flush=True)
                continue
            for _ in range(batch):
                pub, key, how, payload = pool[n % len(pool)]
                pub.put(payload)
                sent[key] += 1
                by_how[how] += 1
                n += 1
            ahead = t0 + n / a.rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            if not rss_third and now - t0 >= a.seconds / 3:
                rss_third = rss(view.pid) or 0
            if now >= next_report:
                next_report += 10
                print(f"  {now - t0:4.0f} s: {n} payloads sent ({n / (now - t0):.0f}/s), {tokens} tokens; swarm view {(rss(view.pid) or 0) / 2**20:.0f} MiB", flush=True)
        elapsed = time.monotonic() - t0
        time.sleep(2.0)  # what is still on its way arrives before anything is counted or closed
        stop.set()
        if spammer.is_alive() or spammer.ident is not None:
            spammer.join(5)
        alive_at_end = {p: c for p, c in procs.items() if rss(p)}
        launcher_rss1 = rss(view.pid) or 0
        for p in pubs.values():
            p.undeclare()
        sess.close()
        sim.wait(timeout=duration + 120)
    finally:
        for c in clients:
            c.close()
        for p in (sim, view):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                p.wait(60)
        log.close()
        view_log.close()
    out = (work / "sim.log").read_text(errors="replace")
    flags = (" --no-token-spam" if a.no_token_spam else "") + (f" --token-role {a.token_role}" if a.token_role != "agent" else "") + "".join(f" --how {h}" for h in a.how or ())
    lines += [f"# python bench/fuzz.py --rate {a.rate:g} --seconds {a.seconds:g} --clients {a.clients} --seed {a.seed}{flags}",
              f"{datetime.now():%Y-%m-%d %H:%M}; {cpu_model()}, {os.cpu_count()} cores; python {platform.python_version()}; swarm sim --realtime, "
              f"{a.robots} robots, recorded; swarm view beside it"]  # fmt: skip
    total = sum(sent.values())
    lines.append(f"sent {total} payloads in {elapsed:.1f} s ({total / elapsed:.0f}/s): " + ", ".join(f"{h} {by_how[h]}" for h in hows))
    lines.append(f"  the fuzzer's own link closed by Zenoh {link_losses}x (the router took nothing within the blocking put's timeout), "
                 f"{paused:.1f} s without a link; what was in its queue then reached no one")  # fmt: skip
    if link_losses:
        failures.append(f"the router stopped taking the fuzzer's payloads: its link was closed {link_losses}x")
    per_kind = Counter()
    for k, v in sent.items():
        per_kind[k.split("/")[0]] += v
    lines.append("  by key kind: " + ", ".join(f"{k} {per_kind[k]}" for k in KINDS) + f"; liveliness tokens declared and undeclared {tokens}")
    # what each process counted
    counted: list[tuple[str, int, int]] = []
    m = re.search(r"rejected payloads (\{[^}]*\}|0)", out)
    sim_rej = sum(int(x) for x in re.findall(r": (\d+)", m[1])) if m and m[1] != "0" else 0
    counted.append(("simulator (cmd_vel)", per_kind["cmd_vel"], sim_rej))
    for r in robots:
        found = re.findall(rf"{r}: final periods .*?rejected (\{{[^}}]*\}}|\d+)", out)
        got = sum(int(x) for x in re.findall(r"(\d+)", found[-1])) if found else -1
        counted.append((f"agent {r} (obs, odom)", sent[f"obs/{r}"] + sent[f"odom/{r}"], got))
    m = re.search(r"rejected payloads: (\{[^}]*\}|0)", out)
    rec_rej = sum(int(x) for x in re.findall(r": (\d+)", m[1])) if m and m[1] != "0" else 0
    counted.append(("recorder (every data key)", total, rec_rej))
    lines.append(f"  {'process':28s} {'sent to it':>10s} {'rejected':>10s}")
    for name, expect, got in counted:
        lines.append(f"  {name:28s} {expect:10d} {got:10d}" + ("" if got == expect else "  MISMATCH"))
        if got != expect:
            failures.append(f"{name}: sent {expect}, counted {got}")
    dead = {p: c for p, c in procs.items() if p not in alive_at_end}
    lines.append(f"processes alive at the end of the fuzz: {len(alive_at_end)} of {len(procs)}" + (f" (gone: {', '.join(dead.values())})" if dead else ""))
    if dead:
        failures.append(f"processes died: {', '.join(dead.values())}")
    grew = launcher_rss1 - rss_third
    lines.append(f"swarm view (its own process) resident memory: {launcher_rss0 / 2**20:.0f} MiB before, {rss_third / 2**20:.0f} MiB at a third "
                 f"of the fuzz, {launcher_rss1 / 2**20:.0f} MiB at its end, with {a.clients} clients that never read "
                 f"(bound: a third -> end +{MEMORY_BOUND >> 20} MiB)")  # fmt: skip
    if grew > MEMORY_BOUND:
        failures.append(f"the viewer's process grew {grew / 2**20:.0f} MiB")
    verdict = [ln for ln in out.splitlines() if ln.startswith("run ")]
    rmse = re.search(r"RMSE [\d.]+ -> ([\d.]+) m", out)
    lines.append(f"swarm sim exit {sim.returncode}: {verdict[-1] if verdict else 'no verdict'}; final RMSE {rmse[1] if rmse else '?'} m")
    if sim.returncode != 0 or not rmse or float(rmse[1]) >= 0.2:
        failures.append("the run did not complete and converge")
    lines.append("fuzz: " + ("PASSED" if not failures else "FAILED: " + "; ".join(failures)))
    text = "\n".join(lines)
    print(text)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fuzz.txt").write_text(text + "\n")
    print(f"logs in {work}")
    return 0 if not failures else 1




if __name__ == "__main__":
    sys.exit(main())
