"""Fault injection for reliability tests and drills: make a chosen robot fail on purpose.

Run config ``inject-fault`` holds comma-separated clauses ``ROBOT:ROUND:KIND[:ACTION]``:

* ``ROBOT`` partition id, ``ROUND`` server round (``*`` = any);
* ``KIND`` ``error`` (the handler raises), ``sleep=S`` (wait S seconds before answering, to miss
  a timeout), ``nan`` (reply a model full of NaN);
* ``ACTION`` the message type it hits: ``train``, ``train.top``, ``train.group``,
  ``train.aggregate``, ``evaluate``, ``query``, ``evaluate.final`` (the final model's delivery)
  (default: every training action).

Example: ``inject-fault = "3:2:error,0:1:error:train.top,5:*:nan"``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from flwr.common import log

from mtf_grasp_app.errors import ConfigError

__all__ = ["Fault", "parse_faults", "fault_for"]

_ACTIONS = ("train", "train.top", "train.group", "train.aggregate", "evaluate", "query", "evaluate.final")


@dataclass(frozen=True)
class Fault:
    """One injected fault."""

    robot: int
    server_round: int | None
    kind: str
    seconds: float
    action: str | None

    def matches(self, robot: int, server_round: int | None, action: str) -> bool:
        """Whether this fault hits ``robot`` handling ``action`` in ``server_round``."""
        if self.robot != robot:
            return False
        if self.server_round is not None and self.server_round != server_round:
            return False
        if self.action is None:
            return action.startswith("train")
        return self.action == action

    def before_reply(self) -> None:
        """Act out ``error`` and ``sleep`` faults (``nan`` is applied to the reply)."""
        if self.kind == "error":
            raise RuntimeError(f"injected fault: robot {self.robot} fails (inject-fault)")
        if self.kind == "sleep":
            log(logging.WARNING, "Injected fault: robot %d sleeps %.1fs", self.robot, self.seconds)
            time.sleep(self.seconds)


def parse_faults(spec: str) -> list[Fault]:
    """Parse the ``inject-fault`` run-config value; raise ConfigError on a malformed clause."""
    faults = []
    for clause in filter(None, (c.strip() for c in spec.split(","))):
        parts = clause.split(":")
        if len(parts) not in (3, 4):
            raise ConfigError("inject-fault", f"clause {clause!r} is not ROBOT:ROUND:KIND[:ACTION]")
        robot, server_round, kind = parts[:3]
        action = parts[3] if len(parts) == 4 else None
        try:
            robot_id = int(robot)
            round_id = None if server_round == "*" else int(server_round)
        except ValueError:
            raise ConfigError("inject-fault", f"clause {clause!r}: ROBOT and ROUND must be integers") from None
        seconds = 0.0
        if kind.startswith("sleep="):
            try:
                seconds = float(kind.split("=", 1)[1])
            except ValueError:
                raise ConfigError("inject-fault", f"clause {clause!r}: sleep=SECONDS") from None
            kind = "sleep"
        if kind not in ("error", "sleep", "nan"):
            raise ConfigError("inject-fault", f"clause {clause!r}: KIND must be error, sleep=S or nan")
        if action is not None and action not in _ACTIONS:
            raise ConfigError("inject-fault", f"clause {clause!r}: ACTION must be one of {', '.join(_ACTIONS)}")
        faults.append(Fault(robot_id, round_id, kind, seconds, action))
    return faults


def fault_for(spec: str, robot: int, server_round: int | None, action: str) -> Fault | None:
    """The first fault of ``spec`` that hits this robot, round and action."""
    return next((f for f in parse_faults(spec) if f.matches(robot, server_round, action)), None)
