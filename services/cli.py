"""`leafgrasp …`: the command line. Runs the same library code as the services, in one process.

This module only wires: each package registers its own sub-commands (`register` in its
`commands` module), and `main` maps errors to exit statuses once, for all of them.

Exit status (CONTRACTS.md): 0 when every scene was processed (whatever each scene's status),
2 for bad arguments or unreadable inputs, 1 for an internal failure.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from functools import partial

from bench import cli as bench_commands
from services.grasp import commands as grasp_commands
from services.perception import commands as perception_commands
from services.ros2_bridge import commands as ros2_commands
from services.sim import commands as sim_commands
from services.site import commands as site_commands
from services.site import replay as site_replay
from services.trainer import commands as trainer_commands
from shared.errors import BadInput, LeafGraspError

__all__ = ["main"]

logger = logging.getLogger("leafgrasp")

# In the order `leafgrasp --help` lists them.
_REGISTER = (
    perception_commands.register,
    sim_commands.register,
    site_commands.register_demo,
    # `plan` perceives first: the command line introduces grasp to perception's front end.
    partial(grasp_commands.register, perception=grasp_commands.PerceptionFrontEnd(
        perception_commands.add_backend_args, perception_commands.make_perception)),
    trainer_commands.register,
    bench_commands.register,
    site_commands.register_stack,
    ros2_commands.register,
    site_replay.register_replay,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="leafgrasp", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)
    for register in _REGISTER:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except BadInput as exc:
        print(f"leafgrasp: error: {exc.message}", file=sys.stderr)
        return 2
    except LeafGraspError as exc:
        print(f"leafgrasp: error: {exc.message}", file=sys.stderr)
        return 2 if exc.http_status < 500 else 1
    except KeyboardInterrupt:
        return 130
    except Exception:  # the contract: an internal failure is exit status 1, with the traceback logged
        logger.exception("internal failure")
        return 1


if __name__ == "__main__":
    sys.exit(main())
