"""A Grid wrapper that meters the model bytes crossing the SuperLink, for any strategy."""

from __future__ import annotations

from collections.abc import Iterable

from flwr.app import Message, RecordDict
from flwr.serverapp import Grid

from .nodes import send_and_receive

__all__ = ["MeteredGrid", "array_bytes"]


def array_bytes(content: RecordDict) -> int:
    """Bytes of all ArrayRecords in a message's content."""
    return sum(record.count_bytes() for record in content.array_records.values())


class MeteredGrid(Grid):
    """Forward everything to ``grid`` and add up the ArrayRecord bytes pushed and pulled.

    ``Grid.send_and_receive`` is done with this wrapper's own push/pull so that it is metered
    too, polling every ``poll_interval`` seconds.
    """

    def __init__(self, grid: Grid, poll_interval: float = 0.2) -> None:
        self.grid = grid
        self.poll_interval = poll_interval
        self.bytes_pushed = 0
        self.bytes_pulled = 0

    @property
    def total_bytes(self) -> int:
        """Model bytes down to robots plus up from robots."""
        return self.bytes_pushed + self.bytes_pulled

    def set_run(self, run) -> None:  # noqa: ANN001 - Flower's Run
        """Forward."""
        self.grid.set_run(run)

    @property
    def run(self):  # noqa: ANN201
        """Forward."""
        return self.grid.run

    def create_message(self, content: RecordDict, message_type: str, dst_node_id: int, group_id: str,
                       ttl: float | None = None) -> Message:
        """Forward."""
        return self.grid.create_message(content, message_type, dst_node_id, group_id, ttl)

    def get_node_ids(self) -> Iterable[int]:
        """Forward."""
        return self.grid.get_node_ids()

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        """Forward, counting the model bytes sent."""
        messages = list(messages)
        self.bytes_pushed += sum(array_bytes(m.content) for m in messages if m.has_content())
        return self.grid.push_messages(messages)

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:
        """Forward, counting the model bytes received."""
        replies = list(self.grid.pull_messages(message_ids))
        self.bytes_pulled += sum(array_bytes(r.content) for r in replies if r.has_content())
        return replies

    def send_and_receive(self, messages: Iterable[Message], *, timeout: float | None = None) -> Iterable[Message]:
        """Push, then pull until all replies arrived or ``timeout`` passed."""
        return send_and_receive(self, list(messages), float("inf") if timeout is None else timeout,
                                self.poll_interval)
