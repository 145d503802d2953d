"""The per-scene generation pipeline: road → traffic → keyframes → patch → corruptor → raster.

Scene i of a dataset with root seed S draws all its randomness from
``SeedSequence(S).spawn(n)[i]``, split into separate generators for the road, the traffic and
the corruptor, so a scene's content depends on (S, i) only, never on the worker that made it
or on how many scenes the dataset has.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simbench.config import from_dict, to_dict
from simbench.data.agents import agent_window
from simbench.data.keyframe import Keyframe
from simbench.data.shard import file_sha256
from simbench.errors import ConfigError, InputFileError
from simbench.perception.config import NoiseConfig
from simbench.perception.corruptor import Corruptor
from simbench.perception.raster import rasterize
from simbench.roads.patch import PatchExtractor
from simbench.roads.source import make_road_source
from simbench.scenario import DatasetSection, Scenario
from simbench.traffic.backend import make_traffic_backend
from simbench.traffic.scene import Scene

SCENE_DT = 0.1  # scenes are 10 Hz (DESIGN §3)


@dataclass(frozen=True)
class SceneSeeds:
    """Independent generators of one scene, from ``SeedSequence(root).spawn(n)[i]``."""

    road: np.random.Generator
    traffic: np.random.Generator
    noise: np.random.Generator

    @classmethod
    def of(cls, root_seed: int, scene_index: int) -> SceneSeeds:
        # SeedSequence(root, spawn_key=(i,)) is exactly SeedSequence(root).spawn(n)[i].
        scene = np.random.SeedSequence(root_seed, spawn_key=(scene_index,))
        road, traffic, noise = (np.random.default_rng(s) for s in scene.spawn(3))
        return cls(road, traffic, noise)


def _whole_steps(key: str, seconds: float, dt: float) -> int:
    steps = seconds / dt
    if abs(steps - round(steps)) > 1e-6:
        raise ConfigError(f"{key} = {seconds} s is not a whole number of {dt} s scene steps")
    return round(steps)


@dataclass(frozen=True)
class KeyframeTiming:
    """Keyframe stride and track horizons, in scene steps."""

    stride: int
    history_steps: int
    future_steps: int

    @classmethod
    def of(cls, dataset: DatasetSection, dt: float) -> KeyframeTiming:
        stride = _whole_steps("1 / dataset.keyframe_hz", 1.0 / dataset.keyframe_hz, dt)
        return cls(
            stride=max(stride, 1),
            history_steps=_whole_steps("dataset.history_s", dataset.history_s, dt),
            future_steps=_whole_steps("dataset.future_s", dataset.future_s, dt),
        )

    def steps(self, num_steps: int) -> np.ndarray:
        """Keyframe steps from `history_steps` to the last step with a full future."""
        return np.arange(self.history_steps, num_steps - self.future_steps, self.stride)


class ScenePipeline:
    """Turns a scenario into keyframes, one scene at a time.

    Building it validates every part of the scenario (road and traffic params, noise table,
    keyframe timing), so configuration errors surface before any work starts.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.road_source = make_road_source(scenario.road.source, scenario.road.params)
        self.backend = make_traffic_backend(scenario.traffic.backend, scenario.traffic.params)
        self.noise = from_dict(NoiseConfig, scenario.noise, "noise")
        self.timing = KeyframeTiming.of(scenario.dataset, SCENE_DT)

    def resolved_config(self) -> dict[str, Any]:
        """The scenario with every default filled in (road, traffic and noise tables too)."""
        config = to_dict(self.scenario)
        config["road"]["params"] = to_dict(self.road_source.config)
        config["traffic"]["params"] = to_dict(self.backend.config)
        config["noise"] = to_dict(self.noise)
        return config

    def input_digests(self) -> dict[str, str]:
        """sha256 of each file the road is read from, keyed "road.<source>.<param>"; {} for
        sources that make their roads. A missing file raises `InputFileError`."""
        out = {}
        for key, path in self.road_source.input_files().items():
            name = f"road.{self.scenario.road.source}.{key}"
            if not path.is_file():
                raise InputFileError(f"{name} not found: {path}")
            out[name] = file_sha256(path)
        return out

    def simulate(self, scene_index: int, root_seed: int, workdir: Path) -> Scene:
        seeds = SceneSeeds.of(root_seed, scene_index)
        build = self.road_source.build(workdir, seeds.road)
        return self.backend.simulate(build, workdir, seeds.traffic)

    def scene_keyframes(self, scene_index: int, root_seed: int) -> list[Keyframe]:
        """Simulate scene `scene_index` in a temporary workdir and cut its keyframes."""
        with tempfile.TemporaryDirectory(prefix=f"simbench-scene-{scene_index}-") as tmp:
            scene = self.simulate(scene_index, root_seed, Path(tmp))
        return self.keyframes(scene, scene_index, SceneSeeds.of(root_seed, scene_index).noise)

    def keyframes(self, scene: Scene, scene_index: int, rng: np.random.Generator) -> list[Keyframe]:
        """The keyframes of `scene`; `rng` drives the corruptor, reset once per scene so that
        consecutive keyframes are correlated through its temporal state."""
        tracks = scene.tracks
        timing = KeyframeTiming.of(self.scenario.dataset, tracks.dt)
        steps = timing.steps(tracks.num_steps)
        steps = steps[tracks.valid[scene.ego_index, steps]]
        if len(steps) == 0:
            ds = self.scenario.dataset
            seconds = tracks.num_steps * tracks.dt
            raise ConfigError(
                f"scene {scene_index} has {tracks.num_steps} steps ({seconds:g} s), too few with "
                f"the ego present for history_s = {ds.history_s} and future_s = {ds.future_s}; "
                "simulate longer scenes"
            )
        patch_cfg = self.scenario.patch
        extractor = PatchExtractor(scene.road_map, patch_cfg.bev, patch_cfg.num_points)
        corruptor = Corruptor(self.noise, patch_cfg.num_points, patch_cfg.bev)
        corruptor.reset(rng, scene.road_map)
        out = []
        for step in steps.tolist():
            ego_pose = tracks.pose(scene.ego_index, step)
            patch = extractor.extract(ego_pose)
            agents = agent_window(
                tracks, scene.ego_index, step, timing.history_steps, timing.future_steps
            )
            occluders = np.delete(agents.boxes, agents.ego_index, axis=0)
            obs = corruptor.corrupt(patch, rng, occluders)
            out.append(
                Keyframe(
                    scene_index=scene_index,
                    step=step,
                    time=step * tracks.dt,
                    ego_pose=ego_pose,
                    gt_classes=patch.classes,
                    gt_points=patch.points,
                    gt_closed=patch.closed,
                    obs_classes=obs.classes,
                    obs_points=obs.points,
                    obs_visible=obs.visible,
                    obs_false_positive=obs.false_positive,
                    obs_gt_index=obs.gt_index,
                    obs_closed=obs.closed,
                    obs_cov=obs.cov,
                    obs_rigid_jacobian=obs.rigid_jacobian,
                    obs_rigid_cov=obs.rigid_cov,
                    raster=rasterize(obs, patch_cfg.bev),
                    agents_history=agents.history,
                    agents_history_valid=agents.history_valid,
                    agents_future=agents.future,
                    agents_future_valid=agents.future_valid,
                    agents_size=agents.size,
                    agents_type=agents.agent_type,
                    agents_track_index=agents.track_index,
                    ego_agent_index=agents.ego_index,
                    gt_law=None if obs.law is None else corruptor.laws(patch),
                    obs_law=obs.law,
                )
            )
        return out
