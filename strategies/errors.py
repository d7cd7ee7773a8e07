"""The exceptions this package raises, in a module that imports nothing else of it.

Both strategy families (:mod:`strategies.mtf_grasp`, :mod:`strategies.screened`) and the grid
helpers raise them, so they live apart from every strategy: catching one never means importing a
strategy module.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["NotEnoughUpdates", "ProtocolError"]


class NotEnoughUpdates(RuntimeError):
    """Raised when too few robots answer, or a round keeps ending with too few usable updates."""


class ProtocolError(RuntimeError):
    """A ClientApp does not answer a message the strategy sends (no handler, or a wrong reply).

    Such a run cannot succeed however long it waits or retries, so it stops at the first sign.

    Attributes
    ----------
    message_type : str
        The message type that was not answered as required (``"query"``, ``"train.top"``, ...).
    node_ids : tuple of int
        The nodes whose ClientApp failed that way.
    """

    def __init__(self, message_type: str, node_ids: Sequence[int], message: str) -> None:
        super().__init__(message)
        self.message_type = message_type
        self.node_ids = tuple(node_ids)
