"""FedNova as a Flower strategy.

Wang et al., "Tackling the Objective Inconsistency Problem in Heterogeneous Federated
Optimization", NeurIPS 2020.
"""

from __future__ import annotations

from collections.abc import Iterable
from logging import INFO, WARNING

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAvg
from flwr.serverapp.strategy.strategy_utils import aggregate_metricrecords

from .aggregation import check_max_extrapolation, fednova_aggregate, fednova_extrapolation, model_problem
from .claims import ReplyLimits
from .replies import Rejection, screen_train_replies

__all__ = ["FedNova"]


class FedNova(FedAvg):
    """Federated normalised averaging.

    Each client reports ``num-examples`` and its normaliser ``||a_i||_1`` as metric
    ``normaliser`` (falling back to ``num-steps``, i.e. plain SGD). The new global model is
    ``x + tau_eff * sum_i p_i (x_i - x) / a_i`` with ``tau_eff = sum_i p_i a_i`` (see
    :func:`strategies.aggregation.fednova_aggregate`). Replies with wrong keys, shapes, dtypes,
    non-finite values or implausible numbers (``limits``, :mod:`strategies.claims`) are rejected
    and counted in :attr:`last_rejections`; a new model that is not finite is refused
    (:attr:`last_model_refused`) and the previous one kept.

    Parameters are those of :class:`flwr.serverapp.strategy.FedAvg`, plus ``limits`` (a
    :class:`~strategies.claims.ReplyLimits`, default ``ReplyLimits()``) and ``max_extrapolation``
    (None, the paper's step, or ``K >= 1``: ``tau_eff`` lowered so that the weights of the updates
    sum to at most ``K``; see :mod:`strategies.aggregation`. Under quantity skew at fixed epochs
    the paper's step diverges once local training saturates; ``K = 1.5`` keeps every such round
    contracting, ``|1 - S| <= 0.5``).
    """

    def __init__(self, *args, limits: ReplyLimits | None = None, max_extrapolation: float | None = None,
                 **kwargs) -> None:  # noqa: D107
        super().__init__(*args, **kwargs)
        self.limits = limits or ReplyLimits()
        self.max_extrapolation = None if max_extrapolation is None else check_max_extrapolation(max_extrapolation)
        self.last_model_refused: str | None = None
        self._current_arrays: ArrayRecord | None = None
        self.last_rejections: list[Rejection] = []
        self.last_tau_eff: float | None = None
        self.last_extrapolation: float | None = None

    def summary(self) -> None:
        """Log summary configuration of the strategy."""
        bound = "" if self.max_extrapolation is None else f", at most {self.max_extrapolation:g} / sum_i p_i / a_i"
        log(INFO, "\t├──> Aggregation: FedNova (tau_eff = sum_i p_i a_i%s)", bound)
        super().summary()

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Configure as FedAvg does, remembering the model the clients start from."""
        self._current_arrays = arrays
        return super().configure_train(server_round, arrays, config, grid)

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Apply the FedNova step to the usable replies."""
        if self._current_arrays is None:
            raise RuntimeError("aggregate_train called before configure_train")
        updates, self.last_rejections = screen_train_replies(replies, self._current_arrays, self.limits)
        log(
            INFO,
            "aggregate_train: %d usable updates, %d rejected",
            len(updates),
            len(self.last_rejections),
        )
        if not updates or sum(u.num_examples for u in updates) == 0:
            return None, None
        arrays, self.last_tau_eff = fednova_aggregate(
            self._current_arrays,
            [u.arrays for u in updates],
            [u.num_examples for u in updates],
            [u.normaliser for u in updates],
            self.max_extrapolation,
        )
        paper_extrapolation = fednova_extrapolation([u.num_examples for u in updates],
                                                    [u.normaliser for u in updates])
        self.last_extrapolation = (paper_extrapolation if self.max_extrapolation is None
                                   else min(paper_extrapolation, self.max_extrapolation))
        self.log_extrapolation(server_round, paper_extrapolation)
        self.last_model_refused = model_problem(arrays, self.limits.max_abs_weight)
        if self.last_model_refused is not None:
            log(WARNING, "aggregate_train: the new model is refused (%s); the previous one is kept",
                self.last_model_refused)
            return None, None
        metrics = aggregate_metricrecords(
            [RecordDict({"metrics": u.metrics}) for u in updates], self.weighted_by_key
        )
        metrics["tau-eff"] = self.last_tau_eff
        metrics["extrapolation"] = self.last_extrapolation
        return arrays, metrics

    def log_extrapolation(self, server_round: int, extrapolation: float) -> None:
        """Log ``S`` of the paper's step (:func:`~strategies.aggregation.fednova_extrapolation`), a warning from 1.5 on.

        ``S`` well above 1 means the clients' step counts differ a lot (e.g. quantity skew at fixed
        epochs): the paper's step then leaves the clients' models behind by ``S - 1`` times their
        mean update whenever local training saturates, and rounds diverge once ``S >= 2`` unless
        ``lr * tau_eff`` is small. With ``max_extrapolation`` the step applied is bounded (logged
        at INFO). Override to change the threshold or silence it.
        """
        if self.max_extrapolation is not None and extrapolation > self.max_extrapolation:
            log(INFO, "aggregate_train: round %d, FedNova's step bounded: the updates weigh %.2fx (the paper's "
                "step: %.2fx; FedAvg: 1x; tau_eff %.1f)", server_round, self.max_extrapolation, extrapolation,
                self.last_tau_eff or 0.0)
            return
        level = WARNING if extrapolation >= 1.5 else INFO
        log(level, "aggregate_train: round %d, FedNova weights the updates %.2fx (FedAvg: 1x; tau_eff %.1f)%s",
            server_round, extrapolation, self.last_tau_eff or 0.0,
            " -- uneven step counts: the aggregate extrapolates past the clients' models" if level == WARNING else "")
