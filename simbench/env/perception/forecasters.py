"""Forecasters of the closed-loop env: K-mode futures of the other agents, ego frame.

Agent states reach the env exactly (no tracking noise); the forecasters differ in what they
make of them:

- ``constant_velocity``: the velocity of the last two history positions, held for F steps.
- ``oracle``: constant velocity of the *true* current velocity vector reported by the
  simulator (not the finite difference). The true future is not known in closed loop — the
  traffic reacts to the ego — so this is the "oracle futures" ablation the env can afford:
  perfect state knowledge, no learned motion model.
- ``predictor``: a trained HiVT-style predictor run, fed the agents' histories (ego first) and
  the estimated map with its uncertainty features.

Both constant-velocity forecasters give one mode of probability 1 (the other K − 1 modes copy
it with probability 0, so the space is the same) and Laplace scales growing linearly with the
horizon t and with the speed v: ``CV_SCALE0 + CV_SCALE_RATE · v · t`` along the agent's
motion (its heading when it stands still) and ``CV_LATERAL_SCALE0 + (CV_LATERAL_SCALE_RATE0 +
CV_LATERAL_SCALE_RATE · v) · t`` across it (at 10 m/s and 3 s: 3.2 m and 0.85 m, about the
constant-velocity errors on SUMO traffic; a standing car stays within 0.2 m / 0.25 m), turned
into scales along the ego-frame axes as |R|·b (the axis-aligned bound of the rotated scales,
as for the predictor's agent-frame scales).
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np

from simbench.data.map_estimate import MapEstimate
from simbench.errors import ConfigError
from simbench.registry import Registry

if TYPE_CHECKING:  # torch is imported only by the predictor forecaster, when it is built
    from simbench.models.predictor.inputs import PredictorInput

CV_SCALE0 = 0.2  # metres
CV_SCALE_RATE = 0.1  # metres per (m/s of speed · s of horizon)
CV_LATERAL_SCALE0 = 0.1  # metres
CV_LATERAL_SCALE_RATE0 = 0.05  # metres per second of horizon
CV_LATERAL_SCALE_RATE = 0.02  # metres per (m/s · s)


@dataclass(frozen=True, eq=False)
class AgentHistory:
    """Tracks of the ego (row 0) and the observed agents (rows 1..A), ego frame.

    position: (1+A, H+1, 2) metres, the last step is the current one; valid: (1+A, H+1) bool;
    heading: (1+A,) current heading, rad; velocity: (1+A, 2) current true velocity, m/s.
    """

    position: np.ndarray
    valid: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray


@dataclass(frozen=True, eq=False)
class ForecastArrays:
    """Forecasts of the A agents (no ego row), ego frame.

    loc: (A, K, F, 2) metres; prob: (A, K), rows sum to 1; scale: (A, K, F, 2) Laplace
    scales along the ego-frame axes, metres.
    """

    loc: np.ndarray
    prob: np.ndarray
    scale: np.ndarray


class ForecasterSettings(Protocol):
    """What `Forecaster.create` is given of the env's config (a `ClosedLoopConfig`, which
    validates the names against `FORECASTERS` and so sits above this module)."""

    @property
    def num_modes(self) -> int: ...
    @property
    def future_steps(self) -> int: ...
    @property
    def history_steps(self) -> int: ...
    @property
    def predictor_run(self) -> str | None: ...
    @property
    def trust_unverified(self) -> bool: ...


class Forecaster(ABC):
    """History + map estimate -> `ForecastArrays` with K modes over F steps of `dt`."""

    name: ClassVar[str]
    # Batched: answers many scenes in one call and keeps no per-episode state (shared by the
    # envs of a vector env, `simbench.env.vector`).
    batched: ClassVar[bool] = False

    def __init__(self, num_modes: int, future_steps: int, dt: float = 0.1) -> None:
        self.num_modes = num_modes
        self.future_steps = future_steps
        self.dt = dt

    @classmethod
    def create(cls, config: ForecasterSettings, dt: float) -> Forecaster:
        """Build from the env's config (what `ClosedLoopEnv` calls)."""
        return cls(config.num_modes, config.future_steps, dt)

    @abstractmethod
    def forecast(self, history: AgentHistory, map_estimate: MapEstimate) -> ForecastArrays: ...

    def forecast_batch(
        self, items: Sequence[tuple[AgentHistory, MapEstimate]]
    ) -> list[ForecastArrays]:
        """`forecast` of each (history, map estimate) in `items` (a predictor batches)."""
        return [self.forecast(*item) for item in items]

    def _constant_velocity(
        self, current: np.ndarray, velocity: np.ndarray, heading: np.ndarray
    ) -> ForecastArrays:
        """CV forecasts from positions (A, 2), velocities (A, 2) and headings (A,)."""
        a, k, f = len(current), self.num_modes, self.future_steps
        t = np.arange(1, f + 1) * self.dt
        path = current[:, None] + t[None, :, None] * velocity[:, None]  # (A, F, 2)
        loc = np.broadcast_to(path[:, None], (a, k, f, 2)).copy()
        prob = np.zeros((a, k))
        prob[:, 0] = 1.0
        speed = np.linalg.norm(velocity, axis=1)
        course = np.where(speed > 0.5, np.arctan2(velocity[:, 1], velocity[:, 0]), heading)
        c, s = np.abs(np.cos(course))[:, None], np.abs(np.sin(course))[:, None]
        v = speed[:, None]
        lon = CV_SCALE0 + CV_SCALE_RATE * v * t  # (A, F)
        lat = CV_LATERAL_SCALE0 + (CV_LATERAL_SCALE_RATE0 + CV_LATERAL_SCALE_RATE * v) * t
        scale = np.stack([c * lon + s * lat, s * lon + c * lat], -1)  # (A, F, 2)
        scale = np.broadcast_to(scale[:, None], (a, k, f, 2)).copy()
        return ForecastArrays(loc, prob, scale)


FORECASTERS: Registry[type[Forecaster]] = Registry("forecaster")


@FORECASTERS.register("constant_velocity")
class ConstantVelocity(Forecaster):
    name = "constant_velocity"

    def forecast(self, history: AgentHistory, map_estimate: MapEstimate) -> ForecastArrays:
        pos, valid = history.position[1:], history.valid[1:]
        both = valid[:, -1] & valid[:, -2]
        vel = np.where(both[:, None], (pos[:, -1] - pos[:, -2]) / self.dt, 0.0)
        return self._constant_velocity(pos[:, -1], vel, history.heading[1:])


@FORECASTERS.register("oracle")
class OracleVelocity(Forecaster):
    name = "oracle"

    def forecast(self, history: AgentHistory, map_estimate: MapEstimate) -> ForecastArrays:
        return self._constant_velocity(
            history.position[1:, -1], history.velocity[1:], history.heading[1:]
        )


@FORECASTERS.register("predictor")
class PredictorForecaster(Forecaster):
    """A trained predictor run (`simbench.models.predictor.run.load_predictor`)."""

    name = "predictor"
    batched = True

    def __init__(
        self,
        num_modes: int,
        future_steps: int,
        history_steps: int,
        run: str | Path,
        dt: float = 0.1,
        trust_unverified: bool = False,
    ) -> None:
        super().__init__(num_modes, future_steps, dt)
        import torch

        from simbench.models.predictor.run import load_predictor

        self._torch = torch
        self.model, cfg, _ = load_predictor(run, trust_unverified)
        mc = cfg.model
        if mc.num_modes != num_modes or mc.future_steps != future_steps:
            raise ConfigError(
                f"predictor run {run} forecasts K = {mc.num_modes} modes over F = "
                f"{mc.future_steps} steps; set num_modes = {mc.num_modes} and horizon_s = "
                f"{mc.future_steps * dt:g}"
            )
        if mc.history_steps > history_steps:
            raise ConfigError(
                f"predictor run {run} needs {mc.history_steps} history steps; set history_s >= "
                f"{mc.history_steps * dt:g}"
            )
        self.rank = mc.map_rank
        self.max_agents = mc.max_agents
        self.invariant = mc.reads_invariant
        self.anchors = mc.lane_anchor

    @classmethod
    def create(cls, config: ForecasterSettings, dt: float) -> Forecaster:
        if not config.predictor_run:
            raise ConfigError("forecaster = 'predictor' needs predictor_run")
        return cls(
            config.num_modes,
            config.future_steps,
            config.history_steps,
            config.predictor_run,
            dt,
            config.trust_unverified,
        )

    def _extras(self, history: AgentHistory, m: MapEstimate, a1: int, pad, t) -> dict:
        """The invariant covariance features and the lane anchors, for predictors that read
        them: Σ of each element is diag(D) + L·Lᵀ from the estimate's marginals and factor
        rows (D = diag(marginal) − rowsum(L²), as the planner samples it), its blocks read
        off the factor rows."""
        from simbench.models.predictor.anchors import batch_anchors
        from simbench.models.predictor.map_features import invariant_features_lowrank

        out = {}
        if self.invariant:
            rows = m.lowrank.astype(np.float64)  # (E, N, 2, R)
            var = np.stack([m.point_cov[..., 0, 0], m.point_cov[..., 1, 1]], -1)
            d = np.maximum(var - (rows**2).sum(-1), 0.0)
            out["map_invariant"] = t(pad(invariant_features_lowrank(m.mean, rows, d)))
        if self.anchors:
            path, ok, lines = batch_anchors(
                history.position[:a1],
                history.valid[:a1],
                history.heading[:a1],
                m.mean,
                m.classes,
                self.future_steps,
                with_elements=True,
            )
            out["lane_anchor"] = t(path)
            out["lane_anchor_valid"] = t(ok, self._torch.bool)
            # the element rows each anchor follows, so a precision gate can fade the anchor
            out["lane_anchor_elements"] = t(lines, self._torch.long)
        return out

    def forecast(self, history: AgentHistory, map_estimate: MapEstimate) -> ForecastArrays:
        return self.forecast_batch([(history, map_estimate)])[0]

    def forecast_batch(
        self, items: Sequence[tuple[AgentHistory, MapEstimate]]
    ) -> list[ForecastArrays]:
        """One forward for all `items`, their scenes padded to the most agents and elements
        (masked: a scene's forecasts do not depend on the others, up to float rounding)."""
        torch = self._torch
        scenes = [self._input(history, m) for history, m in items]
        with torch.inference_mode():
            out = self.model(stack_inputs(scenes))
            loc = out.loc_scene().double().numpy()
            prob = out.probs.double().numpy()
            # Axis-aligned bound of the rotated local-frame scales: |R| b.
            c = out.heading.cos().abs().double()[..., None, None]
            s = out.heading.sin().abs().double()[..., None, None]
            b = out.scale.double()  # (B, A, K, F, 2)
            scale = torch.stack([c * b[..., 0] + s * b[..., 1], s * b[..., 0] + c * b[..., 1]], -1)
            scale = scale.numpy()
        forecasts = []
        for i, (history, _) in enumerate(items):
            a1 = min(len(history.position), self.max_agents)
            fc = ForecastArrays(loc[i, 1:a1], prob[i, 1:a1], scale[i, 1:a1])
            if a1 < len(history.position):  # agents beyond the model's max_agents: CV
                rest = self._constant_velocity(
                    history.position[a1:, -1], history.velocity[a1:], history.heading[a1:]
                )
                fc = ForecastArrays(
                    np.concatenate([fc.loc, rest.loc]),
                    np.concatenate([fc.prob, rest.prob]),
                    np.concatenate([fc.scale, rest.scale]),
                )
            forecasts.append(fc)
        return forecasts

    def _input(self, history: AgentHistory, m: MapEstimate) -> PredictorInput:
        """One scene's `PredictorInput` (batch of 1): the ego and the first agents up to the
        model's `max_agents`, the map with its low-rank rows cut or padded to the model's R."""
        torch = self._torch
        from simbench.models.predictor.inputs import PredictorInput

        a1 = min(len(history.position), self.max_agents)
        lowrank = np.zeros((*m.lowrank.shape[:3], self.rank), np.float32)
        r = min(self.rank, m.lowrank.shape[-1])
        lowrank[..., :r] = m.lowrank[..., :r]
        e = len(m.classes)
        emask = np.ones(max(e, 1), bool)
        if e == 0:  # the model needs one (masked) element
            emask[:] = False

        def pad(x: np.ndarray) -> np.ndarray:
            if e:
                return x
            return np.zeros((1, *x.shape[1:]), x.dtype)

        def t(x: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(x)).to(dtype)[None]

        return PredictorInput(
            history=t(history.position[:a1]),
            history_valid=t(history.valid[:a1], torch.bool),
            heading=t(history.heading[:a1]),
            agent_mask=t(history.valid[:a1, -1], torch.bool),
            map_mean=t(pad(m.mean)),
            map_cov=t(pad(m.point_cov)),
            map_lowrank=t(pad(lowrank)),
            map_score=t(pad(m.scores)),
            map_class=t(pad(m.classes), torch.long),
            map_mask=t(emask, torch.bool),
            **self._extras(history, m, a1, pad, t),
        )


def stack_inputs(scenes: Sequence[PredictorInput]) -> PredictorInput:
    """One `PredictorInput` of the batch-of-1 `scenes`, each padded along dim 1 (agents or map
    elements) to the longest with zeros (False in the masks); the scene itself when alone."""
    import torch

    if len(scenes) == 1:
        return scenes[0]
    first = scenes[0]
    stacked = {}
    for f in dataclasses.fields(first):
        parts = [getattr(s, f.name) for s in scenes]
        if parts[0] is None:
            stacked[f.name] = None
            continue
        if f.name == "lane_anchor_elements":  # (1, A, L) rows, −1 padded along A and L
            shape = [max(p.shape[d] for p in parts) for d in (1, 2)]
            padded = [p.new_full((1, *shape), -1) for p in parts]
            for out, p in zip(padded, parts):
                out[:, : p.shape[1], : p.shape[2]] = p
            stacked[f.name] = torch.cat(padded, 0)
            continue
        width = max(p.shape[1] for p in parts)
        padded = []
        for p in parts:
            if p.shape[1] < width:
                extra = p.new_zeros((1, width - p.shape[1], *p.shape[2:]))
                p = torch.cat([p, extra], 1)
            padded.append(p)
        stacked[f.name] = torch.cat(padded, 0)
    return type(first)(**stacked)


__all__ = [
    "CV_LATERAL_SCALE0",
    "CV_LATERAL_SCALE_RATE",
    "CV_LATERAL_SCALE_RATE0",
    "CV_SCALE0",
    "CV_SCALE_RATE",
    "FORECASTERS",
    "AgentHistory",
    "ConstantVelocity",
    "ForecastArrays",
    "Forecaster",
    "ForecasterSettings",
    "OracleVelocity",
    "PredictorForecaster",
]
