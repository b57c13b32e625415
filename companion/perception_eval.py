"""MOT evaluation of the perception runtime: detector + DAN tracker against SORT.

Both trackers run on the very same detections, frame by frame, over sequences with MOT
ground truth (the harness generates them: ``sitl_harness.sequences.make_sequences``; any
objects with the same fields work). Scored with motmetrics: MOTA, IDF1, ID switches,
precision, recall; plus the healthy/damaged accuracy of matched tracks (class voted so far),
and the geolocation error of the interest points the runtime emits (``Perception.geolocate``,
the very rule the service uses), against the centre of the building each point's track
followed most. `swarm-companion eval perception` is the command line.

Dropped frames (the camera delivered nothing) carry no ground truth and are not scored.
Ground truth less than half visible (cut by the frame edge) is not scored, and a
hypothesis on such a building is left out rather than counted false (MOT17-style ignore).
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, defaultdict

import numpy as np


def motmetrics():
    """motmetrics, with the numpy 2 shim it needs (np.asfarray was removed)."""
    if not hasattr(np, "asfarray"):
        np.asfarray = lambda a, dtype=float: np.asarray(a, dtype=dtype)
    import motmetrics as mm

    return mm


def evaluate(pipeline, sequences, cell_size: float = 20.0, progress: bool = True) -> dict:
    """Figures per setting (the sequences' ``meta["mode"]``) and tracker ("dan", "sort")."""
    from tqdm import tqdm

    out: dict = {"settings": {}}
    by_mode: dict[str, list] = defaultdict(list)
    for s in sequences:
        by_mode[s.meta.get("mode", "normal")].append(s)
    t0 = time.perf_counter()
    with tqdm(
        total=sum(len(s.frames) for s in sequences),
        desc="eval perception",
        disable=not progress,
        leave=False,
    ) as bar:
        for mode, seqs in by_mode.items():
            out["settings"][mode] = _evaluate_setting(pipeline, seqs, cell_size, bar)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def _evaluate_setting(pipeline, sequences, cell_size, bar) -> dict:
    from companion.perception import Perception
    from models.perception_train import MIN_VISIBILITY, gt_arrays, ignore_mask, ignored_boxes

    mm = motmetrics()
    kinds = ("dan", "sort")
    accs = {k: [] for k in kinds}
    cls_ok = {k: [0, 0] for k in kinds}
    geo_err: dict[str, list[float]] = {k: [] for k in kinds}
    false_points = {k: 0 for k in kinds}
    found = {k: 0 for k in kinds}
    n_damaged = 0
    for seq in sequences:
        trackers = {k: pipeline.make_tracker(k) for k in kinds}
        grid = _scene_grid(seq.scene, cell_size)
        perc = {
            k: Perception("unused", seq.camera, grid, lambda s, seq=seq: seq.frames[int(s)].pose)
            for k in kinds
        }
        acc = {k: mm.MOTAccumulator(auto_id=False) for k in kinds}
        hyp_cls: dict[str, dict] = {k: {} for k in kinds}
        gt_cls: dict[int, int] = {}
        seen_damaged: set[int] = set()
        for f in seq.frames:
            bar.update(1)
            if f.image is None:
                continue
            boxes, classes, ids = gt_arrays(f, MIN_VISIBILITY)
            ignored = ignored_boxes(f)
            gt_cls.update(zip(ids.tolist(), classes.tolist(), strict=True))
            seen_damaged.update(int(i) for i, c in zip(ids, classes, strict=True) if c == 1)
            dets, feats = pipeline.detect(f.image)
            for k in kinds:
                reported = trackers[k].update(dets, feats)
                perc[k].geolocate(reported, f.image.shape[1], f.image.shape[0], float(f.index))
                drop = ignore_mask(
                    np.array([t.box for t in reported]).reshape(-1, 4), boxes, ignored
                )
                tracks = [t for t, d in zip(reported, drop, strict=True) if not d]
                hb = np.array([t.box for t in tracks], np.float64).reshape(-1, 4)
                dist = mm.distances.iou_matrix(boxes, hb, max_iou=0.5)
                acc[k].update(ids.tolist(), [t.id for t in tracks], dist, frameid=f.index)
                for t in tracks:
                    hyp_cls[k][(f.index, t.id)] = t.cls
        n_damaged += len(seen_damaged)
        for k in kinds:
            accs[k].append(acc[k])
            ev = acc[k].mot_events
            ev = ev[ev.Type.isin(["MATCH", "SWITCH"])]
            follow: dict[int, Counter] = defaultdict(Counter)
            for (frame, _), row in ev.iterrows():
                oid, hid = int(row.OId), int(row.HId)
                cls_ok[k][0] += int(hyp_cls[k][(frame, hid)] == gt_cls[oid])
                cls_ok[k][1] += 1
                follow[hid][oid] += 1
            got: set[int] = set()
            for tid, (lat, lon) in perc[k].positions().items():
                if tid not in follow:
                    false_points[k] += 1
                    continue
                oid = follow[tid].most_common(1)[0][0]
                b = seq.scene.building(oid)
                e, n = seq.scene.to_local(lat, lon)
                geo_err[k].append(float(math.hypot(e - b.centre[0], n - b.centre[1])))
                if b.cls == "damaged":
                    got.add(oid)
                else:
                    false_points[k] += 1
            found[k] += len(got & seen_damaged)
    result = {}
    for k in kinds:
        mh = mm.metrics.create()
        logging.disable(logging.INFO)  # motmetrics logs its timings on the root logger
        try:
            summ = mh.compute_many(
                accs[k],
                metrics=[
                    "mota",
                    "idf1",
                    "num_switches",
                    "precision",
                    "recall",
                    "num_false_positives",
                    "num_misses",
                    "num_objects",
                ],
                generate_overall=True,
            )
        finally:
            logging.disable(logging.NOTSET)
        row = summ.loc["OVERALL"]
        errs = np.array(geo_err[k])
        result[k] = {
            "mota": round(float(row.mota), 4),
            "idf1": round(float(row.idf1), 4),
            "id_switches": int(row.num_switches),
            "precision": round(float(row.precision), 4),
            "recall": round(float(row.recall), 4),
            "false_positives": int(row.num_false_positives),
            "misses": int(row.num_misses),
            "gt_boxes": int(row.num_objects),
            "class_accuracy": round(cls_ok[k][0] / max(cls_ok[k][1], 1), 4),
            "interest_points": len(errs) + false_points[k],
            "false_interest_points": false_points[k],
            "damaged_found": f"{found[k]}/{n_damaged}",
            "geo_error_median_m": round(float(np.median(errs)), 2) if len(errs) else None,
            "geo_error_p90_m": round(float(np.percentile(errs, 90)), 2) if len(errs) else None,
            "half_cell_m": cell_size / 2,
        }
    return result


def _scene_grid(scene, cell_size: float):
    """A coverage grid over the whole scene (row 0 at its southern edge)."""
    from geo import CoverageGrid

    w_m, h_m = scene.size_m
    lat0, lon0 = scene.to_latlon(-w_m / 2, -h_m / 2)
    return CoverageGrid.from_origin(
        lat0, lon0, max(1, int(h_m // cell_size)), max(1, int(w_m // cell_size)), cell_size
    )
