"""Model calls of an env step as requests, so that a vector env can batch them.

`ClosedLoopEnv.step_requests` is a generator: it yields a `MapRequest` on a perception frame
and a `ForecastRequest` on every step, receives each one's answer, and returns the step's
result. `serve` answers one env's requests one by one (what `ClosedLoopEnv.step` does);
`serve_batch` answers the pending requests of many envs at once, one `estimate_batch` or
`forecast_batch` call per (kind, model), which a trained mapper or predictor runs as one
padded forward (`simbench.env.vector`).
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from simbench.data.map_estimate import MapEstimate
from simbench.env.perception.forecasters import AgentHistory, ForecastArrays, Forecaster
from simbench.env.perception.map_estimators import MapEstimator
from simbench.perception.observation import Observation
from simbench.roads.patch import MapPatch

T = TypeVar("T")


@dataclass(frozen=True, eq=False)
class MapRequest:
    """`estimator.estimate(patch, observation, rank)`."""

    estimator: MapEstimator
    patch: MapPatch
    observation: Observation | None
    rank: int

    def serve(self) -> MapEstimate:
        return self.estimator.estimate(self.patch, self.observation, self.rank)


@dataclass(frozen=True, eq=False)
class ForecastRequest:
    """`forecaster.forecast(history, estimate)`."""

    forecaster: Forecaster
    history: AgentHistory
    estimate: MapEstimate

    def serve(self) -> ForecastArrays:
        return self.forecaster.forecast(self.history, self.estimate)


Request = MapRequest | ForecastRequest
Requests = Generator[Request, Any, T]


def serve(requests: Requests[T]) -> T:
    """Run `requests` to its end, answering each request on its own; its return value."""
    try:
        request = next(requests)
        while True:
            request = requests.send(request.serve())
    except StopIteration as stop:
        return stop.value


def serve_batch(requests: Sequence[Request]) -> list[Any]:
    """The answers to `requests`, in order: the requests of one kind to one model are answered
    by one batched call (`MapEstimator.estimate_batch`, `Forecaster.forecast_batch`)."""
    groups: dict[tuple[type, int], list[int]] = {}
    for i, r in enumerate(requests):
        server = r.estimator if isinstance(r, MapRequest) else r.forecaster
        groups.setdefault((type(r), id(server)), []).append(i)
    answers: list[Any] = [None] * len(requests)
    for (kind, _), index in groups.items():
        batch = [requests[i] for i in index]
        if kind is MapRequest:
            out = batch[0].estimator.estimate_batch(
                [(r.patch, r.observation, r.rank) for r in batch]
            )
        else:
            out = batch[0].forecaster.forecast_batch([(r.history, r.estimate) for r in batch])
        for i, answer in zip(index, out, strict=True):
            answers[i] = answer
    return answers


__all__ = ["ForecastRequest", "MapRequest", "Request", "Requests", "serve", "serve_batch"]
