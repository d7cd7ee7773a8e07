"""One console for the whole app: the grasp core's and data layer's stdlib loggers use Flower's.

grasp/ and data/ log through ``logging.getLogger(__name__)`` so they stay usable without Flower.
In a Flower process (ServerApp, ClientApp, the ``mtf-grasp`` commands) their records should look
like Flower's and reach the same stream, including from Ray actors.
"""

from __future__ import annotations

import logging

__all__ = ["PROJECT_LOGGER", "use_flower_console"]

PROJECT_LOGGER = "mtf_grasp_app"


def use_flower_console(level: int = logging.INFO) -> None:
    """Give the project's logger Flower's console handler (idempotent).

    Records still propagate to the root logger, as Flower's own do, so pytest's ``caplog`` and a
    user's logging configuration see them too.
    """
    project = logging.getLogger(PROJECT_LOGGER)
    for handler in logging.getLogger("flwr").handlers:
        if handler not in project.handlers:
            project.addHandler(handler)
    project.setLevel(level)
