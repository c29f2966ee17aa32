"""One motion service per gantry id, even when two start at the same instant.

Asking "is a motion service alive under this id?" and then declaring one's own token races: two
services that start together both ask before either has declared, both see nobody, both drive the
gantry. So each starting instance first stakes a claim (a liveliness token under
``leafgrasp/<g>/claim/motion/<rank>``, `rank` = its start stamp and a random id) and only then
reads everyone's claims and the alive token:

- a motion service already alive, or a claim that ranks before its own: it lost (exit 2);
- no claim but its own: it won (it keeps the claim for its whole life);
- only claims that rank after its own: those instances will see this one and withdraw, or one of
  them went ahead without seeing it and declares its alive token soon: it waits for either.

Why one winner at most: claims travel the same router, and the router answers a liveliness query
from the tokens it holds, in the order each session sent its messages. Two winners A and B would
each have read no claim but its own after declaring it, so A's read came before B's claim reached
the router and B's read before A's, while each claim came before its owner's read: A's claim <
A's read < B's claim < B's read < A's claim, a contradiction. Why one winner at least: the
earliest-ranked claimant never sees a claim ranked before its own, so it only waits, for the
others to withdraw or for a winner's alive token; the wait is bounded (`settle_s`, longer than
the router's lease on a crashed claimant's session), after which it refuses too: two motion
services on one gantry are worse than none.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from dataclasses import dataclass

import zenoh

from shared.errors import LeafGraspError
from shared.zenoh_io.keys import alive_key, claim_key, claim_pattern
from shared.zenoh_io.liveliness import alive_keys

__all__ = ["DuplicateGantry", "GantryClaim", "claim_gantry", "new_rank"]

log = logging.getLogger(__name__)

SERVICE = "motion"
QUERY_TIMEOUT_S = 1.0  # a liveliness get's round trip is ~1 ms on one router; a second is generous
POLL_S = 0.05
# A claimant that crashed keeps its token until the router's lease on its session ends (10 s by
# default in Zenoh 1.x); a wait must outlast that before it gives up.
SETTLE_S = 30.0


class DuplicateGantry(LeafGraspError):
    """Two motion services claim one gantry id."""

    code = "duplicate_gantry"
    http_status = 409


def new_rank(start_ns: int | None = None) -> str:
    """This instance's place in the order: its wall-clock start (the older instance goes first) and
    a random tie-break, as one key chunk. Two ranks compare as strings (fixed width)."""
    stamp = time.time_ns() if start_ns is None else start_ns
    return f"{stamp:020d}-{secrets.token_hex(6)}"


def _rank_of(key: str) -> str:
    return key.rsplit("/", 1)[-1]


@dataclass
class GantryClaim:
    """A won claim: keep it (its token) for as long as the service runs."""

    key: str
    token: zenoh.LivelinessToken
    waited_s: float

    def release(self) -> None:
        try:
            self.token.undeclare()  # type: ignore[no-untyped-call]
        except zenoh.ZError as exc:  # the session may be closed already: the router drops it then
            log.debug("claim %s not undeclared: %s", self.key, exc)


async def claim_gantry(
    session: zenoh.Session, gantry_id: str, rank: str, *, settle_s: float = SETTLE_S, poll_s: float = POLL_S
) -> GantryClaim:
    """Stake this instance's claim on `gantry_id` and return it once won; DuplicateGantry (the
    claim withdrawn) when another motion service holds the id or wins it."""
    own = claim_key(gantry_id, SERVICE, rank)
    token = session.liveliness().declare_token(own)
    loop = asyncio.get_running_loop()
    started = loop.time()
    try:
        while True:
            problem: str | None = None
            try:
                alive = await alive_keys(session, alive_key(gantry_id, SERVICE), timeout_s=QUERY_TIMEOUT_S)
                claims = await alive_keys(session, claim_pattern(gantry_id, SERVICE), timeout_s=QUERY_TIMEOUT_S)
            except zenoh.ZError as exc:
                problem = f"liveliness query failed: {exc}"
            else:
                if alive:
                    raise DuplicateGantry(
                        f"another motion service is already alive as gantry {gantry_id!r} (liveliness token "
                        f"{alive[0]}); refusing to start a second one: give this gantry its own "
                        "LEAFGRASP_GANTRY_ID or stop the other service")
                others = [c for c in claims if c != own]
                earlier = [c for c in others if _rank_of(c) < rank]
                if earlier:
                    raise DuplicateGantry(
                        f"another motion service is starting as gantry {gantry_id!r} at the same time and goes "
                        f"first (its claim {earlier[0]}, this one {own}); refusing to start a second one: give "
                        "this gantry its own LEAFGRASP_GANTRY_ID or stop the other service")
                if own not in claims:
                    problem = "the router does not show this instance's own claim yet"
                elif not others:
                    waited = loop.time() - started
                    if waited > poll_s:
                        log.info("gantry %s claimed after %.2f s of contention", gantry_id, waited)
                    return GantryClaim(own, token, waited)
                else:
                    problem = f"{len(others)} later claim(s) still staked: {', '.join(others)}"
            if loop.time() - started > settle_s:
                raise DuplicateGantry(
                    f"the claim on gantry {gantry_id!r} did not settle within {settle_s:g} s ({problem}); "
                    "refusing to start rather than risk two motion services on one gantry")
            await asyncio.sleep(poll_s)
    except BaseException:
        GantryClaim(own, token, 0.0).release()
        raise
