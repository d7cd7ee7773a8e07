"""A hostile ClientApp for strategy tests: the toy app (:mod:`tests.strategies.toy_app`) with robots that lie.

A robot's node config says how it misbehaves:

* ``lie`` (a key of :data:`QUERY_LIES`, :data:`METRIC_LIES`, :data:`ARRAY_LIES` or
  :data:`EVALUATION_LIES`) with ``lie-on``
  (a message type): its reply to that message type is rewritten by the lie;
* ``fail-on`` (a message type): it raises on that message type instead, an honest failure, the
  baseline a rejected lie must be indistinguishable from;
* ``poison-scale`` (a float): its training replies carry ``start + scale * (trained - start)``, a
  model that passes every check (finite, right shape, plausible numbers) but pulls the aggregate,
  the case robust aggregation is for.

Every other reply is the toy app's own, so aggregates can still be computed by hand.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable

import numpy as np
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict

from strategies.protocol import ARRAYS_KEY, METRICS_KEY, NORMALISER, NUM_EXAMPLES, NUM_STEPS
from tests.strategies import toy_app

NUM_CLASSES = 3  # the toy robots' class counts have three entries

MetricLie = Callable[[MetricRecord], MetricRecord]
ArrayLie = Callable[[Array], Array]


def _with(metrics: MetricRecord, **values: object) -> MetricRecord:
    """A copy of ``metrics`` with keys (``num_examples`` -> ``num-examples``) replaced."""
    return MetricRecord({**metrics, **{k.replace("_", "-"): v for k, v in values.items()}})


# ---------------------------------------------------------------------------- query lies
# What a robot may claim before the first round. Each must leave it out of the ranking.
QUERY_LIES: dict[str, MetricLie] = {
    "dds-1e9": lambda m: _with(m, dds=1e9),
    "num-examples-1e12": lambda m: _with(m, num_examples=10**12),
    "both-huge": lambda m: _with(m, dds=1e9, num_examples=10**12),
    "num-examples-inf": lambda m: _with(m, num_examples=math.inf),
    "num-examples-nan": lambda m: _with(m, num_examples=math.nan),
    "num-examples-negative": lambda m: _with(m, num_examples=-79),
    "num-examples-fraction": lambda m: _with(m, num_examples=79.5),
    "num-examples-list": lambda m: _with(m, num_examples=[79, 79]),
    "dds-inf": lambda m: _with(m, dds=math.inf),
    "dds-nan": lambda m: _with(m, dds=math.nan),
    "dds-negative": lambda m: _with(m, dds=-1.0),
    "dds-below-one": lambda m: _with(m, dds=0.5),
    "dds-above-classes": lambda m: _with(m, dds=NUM_CLASSES + 0.5),
    "dds-above-samples": lambda m: _with(m, num_examples=2, dds=2.5),
    "dds-without-samples": lambda m: _with(m, num_examples=0, dds=2.0),
}

# ---------------------------------------------------------------------------- training reply lies
# The numbers of a training reply (train, train.top, train.group, train.aggregate).
METRIC_LIES: dict[str, MetricLie] = {
    "num-examples-inflated": lambda m: _with(m, num_examples=int(m[NUM_EXAMPLES]) * 1000),
    "num-examples-1e12": lambda m: _with(m, num_examples=10**12),
    "num-examples-inf": lambda m: _with(m, num_examples=math.inf),
    "num-examples-negative": lambda m: _with(m, num_examples=-1),
    "num-steps-1e9": lambda m: _with(m, num_steps=10**9, normaliser=1e9),
    "num-steps-fraction": lambda m: _with(m, num_steps=2.5),
    "normaliser-inf": lambda m: _with(m, normaliser=math.inf),
    "normaliser-nan": lambda m: _with(m, normaliser=math.nan),
    "normaliser-1e300": lambda m: _with(m, normaliser=1e300),
    "normaliser-1e-300": lambda m: _with(m, normaliser=1e-300),
    "normaliser-negative": lambda m: _with(m, normaliser=-3.0),
    "normaliser-doubled": lambda m: _with(m, normaliser=2 * float(m.get(NORMALISER, m.get(NUM_STEPS, 1)))),
}


# ---------------------------------------------------------------------------- evaluation lies
# What a robot may claim about the global model's quality: averaged weighted by num-examples.
EVALUATION_LIES: dict[str, MetricLie] = {
    "num-examples-inf": lambda m: _with(m, num_examples=math.inf),
    "num-examples-1e12": lambda m: _with(m, num_examples=10**12),
    "num-examples-negative": lambda m: _with(m, num_examples=-5),
    "accuracy-nan": lambda m: _with(m, accuracy=math.nan),
    "accuracy-inf": lambda m: _with(m, accuracy=math.inf),
    "loss-list-with-inf": lambda m: _with(m, loss=[1.0, math.inf]),
}


def _npy_header(shape: tuple[int, ...], descr: str) -> bytes:
    """A valid ``.npy`` version 1.0 header declaring ``shape`` and ``descr`` (no data)."""
    stream = io.BytesIO()
    np.lib.format.write_array_header_1_0(stream, {"descr": descr, "fortran_order": False, "shape": shape})
    return stream.getvalue()


def _payload(array: Array) -> bytes:
    """The data bytes of an honest entry (its ``.npy`` header stripped)."""
    stream = io.BytesIO(array.data)
    np.lib.format.read_magic(stream)
    np.lib.format.read_array_header_1_0(stream)
    return array.data[stream.tell():]


def _raw(array: Array, *, shape: tuple[int, ...] | None = None, stype: str | None = None,
         data: bytes | None = None) -> Array:
    """An Array with chosen metadata or bytes, built without Flower decoding or checking them."""
    return Array(dtype=array.dtype, shape=tuple(array.shape) if shape is None else shape,
                 stype=array.stype if stype is None else stype, data=array.data if data is None else data)


def _scaled(array: Array, values: Callable[[np.ndarray], np.ndarray]) -> Array:
    original = array.numpy()
    return Array(np.ascontiguousarray(values(original).astype(original.dtype)))


# Lies about the model: the first entry of the reply's ArrayRecord ("w" in the toy app) is replaced.
ARRAY_LIES: dict[str, ArrayLie] = {
    "weights-nan": lambda a: _scaled(a, lambda v: np.full_like(v, np.nan)),
    "weights-inf": lambda a: _scaled(a, lambda v: np.full_like(v, np.inf)),
    "weights-1e30": lambda a: _scaled(a, lambda v: np.full_like(v, 1e30)),
    # a .npy header declaring 10^13 float32 (40 TB) before the honest bytes: decoding would
    # ask for the memory first
    "npy-header-1e13": lambda a: _raw(a, data=_npy_header((10**13,), "<f4") + _payload(a)),
    "metadata-shape-1e13": lambda a: _raw(a, shape=(10**13,)),
    "npy-header-float64": lambda a: _raw(a, data=_npy_header(tuple(a.shape), "<f8") + _payload(a)),
    "npy-header-object": lambda a: _raw(a, data=_npy_header(tuple(a.shape), "|O") + _payload(a)),
    "bytes-extra": lambda a: _raw(a, data=a.data + bytes(8)),
    "bytes-truncated": lambda a: _raw(a, data=a.data[:-4]),
    "not-npy": lambda a: _raw(a, data=b"PK\x03\x04 a zip, not .npy" + bytes(64)),
    "stype-unknown": lambda a: _raw(a, stype="torch.save"),
    "stype-pickle": lambda a: _raw(a, stype="pickle"),
}


def lie_kinds(message_type: str) -> list[str]:
    """The lies that make sense in a reply to ``message_type`` (``train.group`` carries no model)."""
    if message_type == "query":
        return list(QUERY_LIES)
    kinds = list(METRIC_LIES)
    if message_type == "train.aggregate":
        # a relay's metrics carry no num-steps: a step lie is a normaliser lie there
        kinds = [k for k in kinds if not k.startswith("num-steps")]
    if message_type != "train.group":
        kinds += list(ARRAY_LIES)
    return kinds


def lied_reply(reply: Message, message: Message, kind: str) -> Message:
    """``reply`` (an honest reply to ``message``) rewritten by the lie ``kind``."""
    content = reply.content
    metrics = content[METRICS_KEY]
    records: dict[str, object] = {}
    if message.metadata.message_type == "query":
        records[METRICS_KEY] = QUERY_LIES[kind](metrics)
    elif message.metadata.message_type == "evaluate":
        records[METRICS_KEY] = EVALUATION_LIES[kind](metrics)
    elif kind in METRIC_LIES:
        records[METRICS_KEY] = METRIC_LIES[kind](metrics)
    else:
        records[METRICS_KEY] = metrics
    if ARRAYS_KEY in content:
        arrays = content[ARRAYS_KEY]
        if kind in ARRAY_LIES:
            first = next(iter(arrays))
            arrays = ArrayRecord({k: (ARRAY_LIES[kind](v) if k == first else v) for k, v in arrays.items()})
        records[ARRAYS_KEY] = arrays
    return Message(RecordDict(records), reply_to=message)


def _poisoned(reply: Message, message: Message, scale: float) -> Message:
    start = message.content[ARRAYS_KEY]
    trained = reply.content[ARRAYS_KEY]
    poisoned = ArrayRecord({k: Array((s.numpy() + scale * (trained[k].numpy() - s.numpy())).astype(s.numpy().dtype))
                            for k, s in start.items()})
    return Message(RecordDict({ARRAYS_KEY: poisoned, METRICS_KEY: reply.content[METRICS_KEY]}), reply_to=message)


def make_app(relay: bool) -> Callable[[Message, Context], Message]:
    """The toy ClientApp (``relay``: with the relay actions) whose robots misbehave as their node config says."""
    inner = toy_app.make_app(relay)

    def app(message: Message, context: Context) -> Message:
        message_type = message.metadata.message_type
        config = context.node_config
        if config.get("fail-on") == message_type:
            raise RuntimeError(f"robot {config['partition-id']} fails {message_type}")
        reply = inner(message, context)
        if config.get("lie") is not None and config.get("lie-on") == message_type:
            return lied_reply(reply, message, str(config["lie"]))
        scale = config.get("poison-scale")
        if scale is not None and message_type == "train" and ARRAYS_KEY in message.content:
            return _poisoned(reply, message, float(scale))
        return reply

    return app


__all__ = ["ARRAY_LIES", "EVALUATION_LIES", "METRIC_LIES", "NUM_CLASSES", "QUERY_LIES", "lie_kinds", "lied_reply",
           "make_app"]
