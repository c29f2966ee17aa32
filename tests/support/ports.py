"""A free block of ports for a whole site (router, ops, trainer, each gantry's services), so an e2e
stack runs beside a site on the defaults and beside the other e2e stacks."""

from __future__ import annotations

import socket

from services.site.stack import OPS_PORT, ROUTER_PORT, TRAINER_PORT, gantry_ports

__all__ = ["free_port_offset"]


def _site_ports(offset: int, gantries: int) -> list[int]:
    ports = [ROUTER_PORT + offset, OPS_PORT + offset, TRAINER_PORT + offset]
    for index in range(1, gantries + 1):
        p = gantry_ports(index, offset)
        ports += [p.perception, p.grasp, p.motion, p.sim]
    return ports


def _bindable(port: int) -> bool:
    with socket.socket() as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port_offset(candidates: range, gantries: int) -> int:
    """The first offset in `candidates` whose site ports are all free (AssertionError when none is)."""
    for offset in candidates:
        if all(_bindable(port) for port in _site_ports(offset, gantries)):
            return offset
    raise AssertionError(f"no free block of ports for a {gantries}-gantry stack at offsets {candidates}")
