"""``swarm compose``: write a docker compose file (and its configs) for a simulated swarm of N robots."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_swarm_argument, one_controller, positive_float, positive_int

NAME = "compose"
HELP = "write a docker compose file for N robots: router, simulator, one agent container per robot (or per K robots), optional recorder"
DESCRIPTION = (
    "Write OUT/compose.yaml and OUT/compose-config/ (scenario.toml, router.json5): a router (swarm router or zenohd), "
    "the simulator, agents r0..rN-1 each in its own container, and with --record the recorder writing "
    "OUT/recordings/run.mcap; health checks by swarm status, restart policies (router and agents come back after a "
    "crash; the simulator's exit ends the run). Run it with OUT/run.sh: up --detach, the logs followed until the simulator "
    "exits, then every container stopped; its exit status is the simulator's (docker compose or docker-compose). Not "
    "up --exit-code-from simulator: that stops the whole swarm when any container exits, before its restart policy "
    "brings it back. The image comes from make image. With --secure, OUT/compose-config/secure/ holds "
    "a certificate, a key and a password per process (swarm secure-config), mode 0600 in folders of mode 0700 (the CA's "
    "key is discarded after signing); each container mounts only its own identity's files and the read-only status "
    "identity of its health check. Run by root, the files are given to the images' user (uid 10001); run by another "
    "user, they stay that user's and every container runs as that user."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.ops.compose import IMAGE, ROUTERS, ZENOHD_IMAGE

    p.add_argument("--robots", type=positive_int, required=True, help="number of robots (agents r0..rN-1)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for compose.yaml and compose-config/")
    p.add_argument("--scenario", metavar="FILE.toml", help="scenario (default: the Fig. 6b profile); --robots overrides its count")
    p.add_argument("--controller", type=one_controller, default="bayesian", help="every agent's estimator (default bayesian)")
    p.add_argument("--duration", type=positive_float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--seed", type=int, help="(default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="real-time clocks instead of lockstep")
    p.add_argument("--record", action="store_true", help="add the recorder: OUT/recordings/run.mcap")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS, a password per process and the generated access rules (default deny); one robot per agent container, one host")  # fmt: skip
    p.add_argument("--hosts", type=positive_int, default=1,
                   help="spread the swarm over H hosts (H Docker networks): a router per host, linked to the first; agents alternate")  # fmt: skip
    p.add_argument("--agents-per-process", type=positive_int, default=1, metavar="K",
                   help="one agent container per K robots (agent-r0-r2: swarm agent --robots r0,r1,r2); default 1: one per robot")  # fmt: skip
    p.add_argument("--router", choices=ROUTERS, default="swarm", help="the router: swarm router (default) or zenohd")
    p.add_argument("--image", default=IMAGE, help=f"the project's image (default {IMAGE})")
    p.add_argument("--zenohd-image", default=ZENOHD_IMAGE, help=f"with --router zenohd (default {ZENOHD_IMAGE})")
    add_swarm_argument(p, default="compose")


def run(args: argparse.Namespace) -> int:
    import msgspec

    from services.config.paths import writable_dir
    from services.config.scenario import PROFILES, load_scenario
    from services.ops.compose import ComposeSettings, write_compose

    from .common import CLIError, revalidated

    scn = load_scenario(args.scenario) if args.scenario else PROFILES["fig6b"]
    changes: dict[str, object] = {"runs": 1, "controllers": [args.controller], "world": msgspec.structs.replace(scn.world, robots=args.robots)}
    if args.duration is not None:
        changes["duration"] = args.duration
    if args.seed is not None:
        changes["seed"] = args.seed
    scn = revalidated(scn, changes)
    out = writable_dir(Path(args.out))
    try:
        settings = ComposeSettings(
            scenario=scn, controller=args.controller, realtime=args.realtime, record=args.record, secure=args.secure,
            router=args.router, swarm=args.swarm, image=args.image, zenohd_image=args.zenohd_image, hosts=args.hosts,
            agents_per_process=args.agents_per_process,
        )  # fmt: skip
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    files = write_compose(settings, out)
    print(f"wrote {', '.join(str(f) for f in files)}")
    print(f"run it: {out / 'run.sh'}    (then: cd {out} && docker compose down)")
    return 0
