"""The exceptions this package raises, in a module that imports nothing else of it.

Both strategy families (:mod:`strategies.mtf_grasp`, :mod:`strategies.screened`) and the grid
helpers raise them, so they live apart from every strategy: catching one never means importing a
strategy module.
"""

from __future__ import annotations

__all__ = ["NotEnoughUpdates"]


class NotEnoughUpdates(RuntimeError):
    """Raised when too few robots answer, or a round keeps ending with too few usable updates."""
