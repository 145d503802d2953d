"""MapTR-protocol mAP throughput: `simbench.metrics.map_ap.MapAP` vs a per-pair shapely loop.

The dataset is `--data DIR` or, by default, 4 generated scenes of `correlated` (seed 0:
200 keyframes). Predictions are MapTR-style top-50 detections per keyframe made from the
corruptor's observations (`observation_predictions`) or, with `--mapper RUN`, a trained
mapper's top-k detections as `evaluate_mapper` feeds them. Both implementations evaluate
the same frames:

- ``simbench``: `MapAP` (vectorised resampling; pairs ruled out by bounds first, batched
  Chamfer distances, the buffer test settled from point distances or by shapely);
- ``per_pair``: the same protocol written straightforwardly: every line resampled with
  shapely's `interpolate`, its 2 m flat/mitre buffer built once, then for every
  (prediction, GT) pair of a class a shapely `intersects` and, for candidates, a scipy
  `cdist` Chamfer distance, greedy matching per threshold, AP per class and threshold.

`--preds shifted` (GT copies moved 0-2.5 m, some reversed) and `--preds stubs` (short
pieces, collinear pieces just past a GT's end, zero-length and one-point predictions) are
harder cases for the prefilter.

Prints one JSON object: frames, predictions and GT elements, CPU seconds (process time, the
best of `--repeats`) and frames per CPU-second of each, the speed-up ratio, wall seconds,
and the largest |AP difference| between the two (they must agree). With `--maptr DIR` (a
checkout of hustvl/MapTR; its code is imported from there, not shipped here) it also runs
MapTR's own evaluation on the same frames (`maptr_runner`) and adds its CPU seconds, the
speed-up against it, the largest |AP difference| (MapTR computes AP in float32) and the
number of TP/FP decisions that differ.

    python benchmarks/map_ap.py [--data DIR] [--mapper RUN | --preds observations|shifted|stubs]
        [--repeats 3] [--maptr MAPTR_CHECKOUT]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely
import torch
from scipy.spatial.distance import cdist

from simbench.metrics.map_ap import BUFFER_RADIUS, EVAL_POINTS, THRESHOLDS, MapAP
from simbench.roads.types import CLASS_NAMES

Frame = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def observation_predictions(kf, rng: np.random.Generator, k: int = 50) -> Frame:
    """MapTR-style top-k detections made from the corruptor's observation of a keyframe.

    Every observed element (noisy, truncated, with the corruptor's false positives) enters
    under each class, like a query in MapTR's top-k over (query, class) pairs: its own class
    with a score in [0.3, 1), the others in [0, 0.3); the `k` best are kept.
    """
    n_obs, n_cls = len(kf.obs_classes), len(CLASS_NAMES)
    scores = rng.uniform(0.0, 0.3, (n_obs, n_cls))
    scores[np.arange(n_obs), kf.obs_classes] = rng.uniform(0.3, 1.0, n_obs)
    top = np.argsort(-scores.ravel(), kind="stable")[:k]
    query, classes = np.divmod(top, n_cls)
    return (
        classes.astype(np.int64),
        scores.ravel()[top],
        kf.obs_points[query].astype(np.float64),
        kf.gt_classes.astype(np.int64),
        kf.gt_points.astype(np.float64),
    )


def shifted_predictions(kf, rng: np.random.Generator) -> Frame:
    """1-2 copies of each GT element moved 0-2.5 m in a random direction, 30 % reversed."""
    classes, scores, points = [], [], []
    for c, p in zip(kf.gt_classes, kf.gt_points.astype(np.float64)):
        for _ in range(int(rng.integers(1, 3))):
            ang, mag = rng.uniform(0, 2 * np.pi), rng.uniform(0, 2.5)
            q = p + mag * np.array([np.cos(ang), np.sin(ang)])
            points.append(q[::-1] if rng.random() < 0.3 else q)
            classes.append(c)
            scores.append(rng.random())
    gt = (kf.gt_classes.astype(np.int64), kf.gt_points.astype(np.float64))
    return (np.array(classes, np.int64), np.array(scores), points, *gt)


def stub_predictions(kf, rng: np.random.Generator) -> Frame:
    """Per GT element: a 0.5-3 m piece of it, a 0.5-2 m collinear piece 0.05-0.3 m past its
    end, and with probability 0.2 each a zero-length and a one-point prediction."""
    classes, scores, points = [], [], []

    def add(c: int, q: np.ndarray) -> None:
        classes.append(c)
        scores.append(rng.random())
        points.append(q)

    for c, p in zip(kf.gt_classes, kf.gt_points.astype(np.float64)):
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        if s[-1] < 0.5:
            continue
        ln = min(rng.uniform(0.5, 3.0), s[-1])
        t = np.linspace(s0 := rng.uniform(0, s[-1] - ln), s0 + ln, 10)
        add(c, np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1))
        u = (p[-1] - p[-2]) / max(float(np.linalg.norm(p[-1] - p[-2])), 1e-9)
        gap, ln2 = rng.uniform(0.05, 0.3), rng.uniform(0.5, 2.0)
        add(c, np.array([p[-1] + gap * u, p[-1] + (gap + ln2) * u]))
        if rng.random() < 0.2:
            add(c, np.repeat(p[:1], 20, axis=0))
        if rng.random() < 0.2:
            add(c, p[:1])
    gt = (kf.gt_classes.astype(np.int64), kf.gt_points.astype(np.float64))
    return (np.array(classes, np.int64), np.array(scores), points, *gt)


SUITES = {
    "observations": observation_predictions,
    "shifted": shifted_predictions,
    "stubs": stub_predictions,
}


def mapper_predictions(dataset, run: Path) -> list[Frame]:
    """A trained mapper's top-k detections per keyframe, as `evaluate_mapper` feeds them."""
    from simbench.models.mapper.predict import detections, iterate_outputs
    from simbench.models.mapper.run import load_mapper_run

    torch.set_num_threads(1)
    model, _, _ = load_mapper_run(run)
    frames = []
    for batch, out in iterate_outputs(model, dataset, batch_size=8):
        for b in range(out.logits.shape[0]):
            det = detections(out, b)
            valid = batch["gt_mask"][b]
            frames.append(
                (
                    det.classes.numpy(),
                    det.scores.double().numpy(),
                    det.points.double().numpy(),
                    batch["gt_classes"][b, valid].numpy(),
                    batch["gt_points"][b, valid].double().numpy(),
                )
            )
    return frames


def load_frames(
    data: Path | None,
    mapper: Path | None = None,
    preds: str = "observations",
    scenes: int = 4,
    seed: int = 0,
) -> list[Frame]:
    """[(pred_classes, pred_scores, pred_points (P, N, 2), gt_classes, gt_points (G, N, 2))]."""
    from simbench.data import generate_dataset, open_dataset, with_overrides
    from simbench.scenario import load_scenario

    with tempfile.TemporaryDirectory() as tmp:
        if data is None:
            data = Path(tmp) / "data"
            scenario = with_overrides(load_scenario("correlated"), scenes=scenes, seed=seed)
            generate_dataset(scenario, data, workers=1, progress=False)
        dataset = open_dataset(data)
        if mapper is not None:
            return mapper_predictions(dataset, mapper)
        rng = np.random.default_rng(seed)
        return [SUITES[preds](dataset[i], rng) for i in range(len(dataset))]


def run_simbench(frames: list[Frame]) -> dict:
    metric = MapAP()
    for frame in frames:
        metric.update(*frame)
    return metric.compute()["AP"]


def _resample(points: np.ndarray) -> np.ndarray:
    line = shapely.LineString(points)
    dist = np.linspace(0.0, line.length, EVAL_POINTS)
    return np.array([line.interpolate(d).coords[0] for d in dist])


def _buffer(points: np.ndarray) -> shapely.Geometry:
    return shapely.LineString(points).buffer(BUFFER_RADIUS, cap_style="flat", join_style="mitre")


def _ap(flags: list[tuple[float, bool]], num_gt: int) -> float:
    if num_gt == 0:
        return 0.0
    flags = sorted(flags, key=lambda f: -f[0])  # Python's sort is stable, as MapAP's
    tp = np.cumsum([f[1] for f in flags], dtype=np.float64)
    recall = tp / num_gt
    precision = tp / np.arange(1, len(flags) + 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


def run_per_pair(frames: list[Frame]) -> dict:
    """The same protocol, one pair at a time."""
    flags = {(c, t): [] for c in range(len(CLASS_NAMES)) for t in THRESHOLDS}
    num_gt = [0] * len(CLASS_NAMES)
    for pc, ps, pp, gc, gp in frames:
        for c in range(len(CLASS_NAMES)):
            kept = [i for i in np.flatnonzero(pc == c) if len(pp[i]) >= 2]  # MapTR drops the rest
            preds = [(float(ps[i]), _resample(pp[i])) for i in kept]
            gts = [_resample(gp[j]) for j in np.flatnonzero(gc == c)]
            num_gt[c] += len(gts)
            gt_buf = [_buffer(g) for g in gts]
            nearest = []
            for _, p in preds:
                best, best_cd = -1, np.inf
                p_buf = _buffer(p)
                for j, g in enumerate(gts):
                    if p_buf.intersects(gt_buf[j]):
                        d = cdist(p, g)
                        cd = (d.min(axis=1).mean() + d.min(axis=0).mean()) / 2
                        if cd < best_cd:
                            best, best_cd = j, cd
                nearest.append((best, best_cd))
            order = sorted(range(len(preds)), key=lambda i: -preds[i][0])
            for t in THRESHOLDS:
                covered = set()
                for i in order:
                    j, cd = nearest[i]
                    ok = j >= 0 and cd <= t and j not in covered
                    if ok:
                        covered.add(j)
                    flags[(c, t)].append((preds[i][0], ok))
    return {
        name: {f"{t:g}": _ap(flags[(c, t)], num_gt[c]) for t in THRESHOLDS}
        for c, name in enumerate(CLASS_NAMES)
    }


def maptr_runner(checkout: Path):
    """MapTR's own evaluation from a checkout of hustvl/MapTR, unchanged, as a function
    frames -> (cls_aps (3, 4), per-class TP flags): `format_res_gt_by_classes`, `eval_map` at
    each threshold, and `cls_aps.mean(0).mean()` as its `_evaluate_single` reports it.

    Stand-ins for what it imports but this needs not: mmcv's Timer / print_log / dump (the
    dump would pickle to disk), mmdet's bbox_overlaps and terminaltables (unused), and a
    serial Pool (no inter-process cost is charged to MapTR). MapTR was written for shapely
    1.8, whose STRtree.query returns geometries; shapely 2 returns indices, so its STRtree
    is wrapped to return the geometries.
    """
    import contextlib
    import io
    import sys
    import types

    mmcv = types.ModuleType("mmcv")
    mmcv.Timer = type(
        "Timer", (), {"since_start": lambda s: 0.0, "since_last_check": lambda s: 0.0}
    )
    mmcv.dump = lambda *a, **k: None
    mmcv.utils = types.ModuleType("mmcv.utils")
    mmcv.utils.print_log = lambda *a, **k: None
    stubs = {"mmcv": mmcv, "mmcv.utils": mmcv.utils, "terminaltables": types.ModuleType("t")}
    stubs["terminaltables"].AsciiTable = object
    for name in (
        "mmdet",
        "mmdet.core",
        "mmdet.core.evaluation",
        "mmdet.core.evaluation.bbox_overlaps",
    ):
        stubs[name] = types.ModuleType(name)
    stubs["mmdet.core.evaluation.bbox_overlaps"].bbox_overlaps = None
    sys.modules.update({k: v for k, v in stubs.items() if k not in sys.modules})
    sys.path.insert(0, str(checkout / "projects" / "mmdet3d_plugin" / "datasets"))
    import map_utils.mean_ap as mean_ap
    import map_utils.tpfp as tpfp
    import map_utils.tpfp_chamfer as tpfp_chamfer

    class STRtree:
        def __init__(self, geoms):
            self.geoms = list(geoms)
            self.tree = shapely.STRtree(self.geoms)

        def query(self, geom):
            return [self.geoms[i] for i in self.tree.query(geom)]

    class SerialPool:
        def __init__(self, *args) -> None:
            pass

        def starmap(self, fn, args):
            return [fn(*a) for a in args]

        def close(self) -> None:
            pass

    tpfp_chamfer.STRtree = STRtree
    mean_ap.Pool = SerialPool

    def run(frames: list[Frame]):
        gen, ann = [], []
        for pc, ps, pp, gc, gp in frames:
            preds = zip(pc.tolist(), ps.tolist(), pp)
            vec = [
                {"pts": np.asarray(p).tolist(), "type": c, "confidence_level": s}
                for c, s, p in preds
            ]
            gen.append({"vectors": vec})
            ann.append(
                {"vectors": [{"pts": p.tolist(), "type": c} for c, p in zip(gc.tolist(), gp)]}
            )
        cpu = time.process_time()
        with contextlib.redirect_stdout(io.StringIO()):
            gens, gts = mean_ap.format_res_gt_by_classes(
                str(checkout / "results.json"), gen, ann, cls_names=CLASS_NAMES,
                num_pred_pts_per_instance=20, eval_use_same_gt_sample_num_flag=True,
            )  # fmt: skip
            cls_aps = np.zeros((len(THRESHOLDS), len(CLASS_NAMES)))
            for i, thr in enumerate(THRESHOLDS):
                _, res = mean_ap.eval_map(
                    gen, ann, gens, gts, threshold=thr, cls_names=CLASS_NAMES,
                    logger="silent", num_pred_pts_per_instance=20, metric="chamfer",
                )  # fmt: skip
                cls_aps[i] = [r["ap"] for r in res]
        cpu = time.process_time() - cpu
        flags = {
            (c, i): np.concatenate(
                [
                    tpfp.custom_tpfp_gen(g, t, threshold=thr, metric="chamfer")[0]
                    for g, t in zip(gens[name], gts[name])
                ]
            )
            for c, name in enumerate(CLASS_NAMES)
            for i, thr in enumerate(THRESHOLDS)
        }
        return cls_aps, flags, cpu

    return run


def compare_with_maptr(frames: list[Frame], checkout: Path, ours_cpu: float) -> dict:
    """MapTR's CPU seconds, the speed-up, and the differences in AP and in TP decisions."""
    cls_aps, flags, cpu = maptr_runner(checkout)(frames)
    metric = MapAP()
    for frame in frames:
        metric.update(*frame)
    ap = metric.compute()["AP"]
    ours = np.array([[ap[n][f"{t:g}"] for n in CLASS_NAMES] for t in THRESHOLDS])
    flag_diff = 0
    for (c, i), theirs in flags.items():
        mine = np.concatenate([f[i] for f in metric._tp[c]]) if metric._tp[c] else np.zeros(0)
        flag_diff += int((mine != theirs).sum()) if len(mine) == len(theirs) else len(theirs)
    return {
        "maptr_cpu_s": round(cpu, 3),
        "maptr_frames_per_cpu_s": round(len(frames) / cpu, 1),
        "speedup_vs_maptr": round(cpu / ours_cpu, 1),
        "maptr_mAP": float(cls_aps.mean(0).mean()),
        "max_abs_ap_diff_vs_maptr": float(np.abs(cls_aps - ours).max()),
        "tp_decisions_differing_from_maptr": flag_diff,
    }


def timed(fn, frames: list[Frame], repeats: int) -> tuple[dict, float, float]:
    """(result, best CPU seconds, wall seconds of that run)."""
    best_cpu, best_wall, result = np.inf, np.inf, {}
    for _ in range(repeats):
        cpu, wall = time.process_time(), time.perf_counter()
        result = fn(frames)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        if cpu < best_cpu:
            best_cpu, best_wall = cpu, wall
    return result, best_cpu, best_wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="a generated dataset (default: 4 scenes)")
    parser.add_argument("--mapper", type=Path, help="a trained mapper run (default: observations)")
    parser.add_argument("--preds", choices=sorted(SUITES), default="observations")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--maptr", type=Path, help="a hustvl/MapTR checkout: also time it")
    args = parser.parse_args()
    frames = load_frames(args.data, args.mapper, args.preds)
    ours, ours_cpu, ours_wall = timed(run_simbench, frames, args.repeats)
    base, base_cpu, base_wall = timed(run_per_pair, frames, max(1, args.repeats - 2))
    diff = max(abs(ours[n][k] - base[n][k]) for n in ours for k in ours[n])
    n = len(frames)
    maptr = compare_with_maptr(frames, args.maptr, ours_cpu) if args.maptr else {}
    print(
        json.dumps(
            {
                "preds": "mapper" if args.mapper else args.preds,
                "frames": n,
                "predictions": int(sum(len(f[0]) for f in frames)),
                "gt_elements": int(sum(len(f[3]) for f in frames)),
                "simbench_cpu_s": round(ours_cpu, 3),
                "simbench_frames_per_cpu_s": round(n / ours_cpu, 1),
                "simbench_wall_s": round(ours_wall, 3),
                "per_pair_cpu_s": round(base_cpu, 3),
                "per_pair_frames_per_cpu_s": round(n / base_cpu, 1),
                "per_pair_wall_s": round(base_wall, 3),
                "speedup_vs_per_pair": round(base_cpu / ours_cpu, 1),
                "max_abs_ap_diff": diff,
                "mAP": float(np.mean([v for a in ours.values() for v in a.values()])),
                **maptr,
            }
        )
    )


if __name__ == "__main__":
    main()
