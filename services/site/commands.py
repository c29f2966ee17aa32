"""`leafgrasp demo`, `leafgrasp up` and `leafgrasp router`: the site's own commands.

Light at import (building the `leafgrasp` parser must not load OpenCV or the services): each
command imports what it runs when it runs.
"""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

from shared.errors import BadInput

__all__ = ["register_demo", "register_stack"]


def cmd_demo(args: argparse.Namespace) -> int:
    if args.offline:
        from services.site.demo_offline import run_offline_demo

        return run_offline_demo(args.out, args.seed, args.difficulty)
    from services.site.demo import run_demo

    if args.plants < 1:
        raise BadInput("--plants must be at least 1")
    return asyncio.run(run_demo(args.root, args.out, plants=args.plants, timeout_s=args.timeout_s,
                                ros2_domain=args.ros2_domain))


def cmd_up(args: argparse.Namespace) -> int:
    from services.site.stack import StackLayout
    from services.site.up import run_stack

    if args.ros2_domain is not None and not 0 <= args.ros2_domain <= 232:
        raise BadInput("--ros2-domain must be a ROS 2 domain id, 0..232")
    layout = StackLayout(root=args.root.resolve(), gantries=args.gantries, ros2_domain=args.ros2_domain)
    return asyncio.run(run_stack(layout))


def cmd_provision(args: argparse.Namespace) -> int:
    from services.site.up import provision_site

    provision_site(zenoh_dir=args.zenoh_dir, gantry_ids=args.gantries, private_key_dir=args.private_key_dir,
                   public_key_dir=args.public_key_dir, router_listen=args.router_listen,
                   router_config=args.router_config, router_dictionary_path=args.router_dictionary_path)
    print(f"provisioned: zenoh credentials for {', '.join(args.gantries)} and the site, router config "
          f"{args.router_config}, release public key in {args.public_key_dir}", flush=True)
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from shared.router import run_router

    run_router(args.listen)
    return 0


def register_demo(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `demo` (online through the stack, or `--offline` in this process)."""
    p = sub.add_parser("demo", help="the main job on the embedded default (simulated greenhouse)")
    p.add_argument("--offline", action="store_true", help="one scene → perception → plan in this process")
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--difficulty", choices=["easy", "medium", "hard", "dense"])
    p.add_argument("--plants", type=int, default=4, help="plants of the simulated bed to sample")
    p.add_argument("--root", type=Path, default=Path("runs/stack"), help="runtime folder of the stack")
    p.add_argument("--timeout-s", type=float, default=900.0)
    p.add_argument("--ros2-domain", type=int, default=None, help="also run the ROS 2 bridge, in this domain")
    p.set_defaults(func=cmd_demo)


def register_stack(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `up` (the whole site as child processes on 127.0.0.1) and `router`."""
    p = sub.add_parser("up", help="router, sim, perception/grasp/motion per gantry and the trainer, as processes")
    p.add_argument("--gantries", type=int, default=1)
    p.add_argument("--ros2-domain", type=int, default=None,
                   help="a ROS 2 bridge beside each gantry: its topics on rmw_zenoh keys of this domain")
    p.add_argument("--root", type=Path, default=Path("runs/stack"), help="runtime folder (data, keys)")
    p.set_defaults(func=cmd_up)
    p = sub.add_parser("provision", help="credentials, router config and release keys for a container deployment")
    p.add_argument("--zenoh-dir", type=Path, required=True, help="where each service's Zenoh credentials go")
    p.add_argument("--gantries", nargs="+", default=["g1"], help="gantry ids")
    p.add_argument("--private-key-dir", type=Path, required=True, help="the trainer's key folder")
    p.add_argument("--public-key-dir", type=Path, required=True, help="the gantries' key folder (public key only)")
    p.add_argument("--router-listen", default="tcp/0.0.0.0:7447")
    p.add_argument("--router-config", type=Path, required=True, help="router config to write (zenohd -c FILE)")
    p.add_argument("--router-dictionary-path", help="router/usrpwd.txt as the router's container sees it")
    p.set_defaults(func=cmd_provision)
    p = sub.add_parser("router", help="a Zenoh router (zenoh-python in router mode)")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447")
    p.set_defaults(func=cmd_router)
