"""``sim conveyor``: the SCARA sorts, stacks or packs what its detector finds on the belt.

Objects come in waves: each wave, a few objects of the three classes and some look-alikes are
dropped upstream on the belt, which carries them 0.3 m under the arm and stops.  Then, until the
detector finds nothing the task wants, one pick cycle after another:

1. the camera looks down at the belt (``look`` pose) and the detector runs on the RGB-D render;
2. every box's object is located in the base frame from the depth (eqs. 5, 7-9,
   :mod:`surgkit.systems.detection.pointcloud`); the task picks one (the highest first, since it
   may lie on others; for the stack, the class of the next level);
3. the camera moves over it and looks again, from straight above, where only top faces show and
   the height map is the object's own; that detection's location and class are the ones used;
4. closed-form IK (both elbows, the limits), the cup down to the object through the servos,
   suction, lift, carry to the destination of the detected class, lower, release
   (:mod:`surgkit.systems.detection.pick`).

When the wave is done the physics settles and every placed object is judged at rest
(:func:`surgkit.systems.detection.tasks.judge`); then the stations and the belt are cleared.
Ground truth is read only to score (and by the ``oracle`` detector): the localisation error is the 3-D distance between the
estimate of step 3 and the true centre of mass of the nearest object (:func:`pointcloud.true_centre`).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.metrics.smoothness import wilson_ci
from surgkit.systems.detection import objects as obj
from surgkit.systems.detection.detectors import SCORE_MIN, Detector, View, make_detector
from surgkit.systems.detection.pick import Arm
from surgkit.systems.detection.pointcloud import depth_to_base, highest_z, locate, lowest_z, true_centre
from surgkit.systems.detection.tasks import STACK_ORDER, TASKS, Stations, TaskState, judge

WAVE_CLASS_OBJECTS = {"sort": 4, "pack": 4, "stack": 3}
CONVEY_M = 0.30  # how far the belt carries a wave
SPREAD_M = 0.09  # objects land within +-spread of the look point (less across the belt, to stay on it)
SEPARATION = 0.8  # footprint circles (which overstate most shapes) may overlap by this much
LOOP_TIMESTEP_S = 0.004  # the loop's physics step (data generation settles at 2 ms; picks behave the same at 4)
LOOK_OFFSETS_M = (0.0, -0.08, 0.08)  # look poses along the belt (y) from its middle
MATCH_M = 0.06  # a second-look detection belongs to the first-look target within this distance
SAME_M = 0.015  # second-look boxes whose objects are this close are one object (one box per class)


class ConveyorLoop:
    """The scene, its camera, the arm and a detector, for one task.

    :param task: ``sort``, ``stack`` or ``pack``.
    :param detector: from :func:`make_detector`.
    """

    def __init__(self, task: str, detector: Detector, stations: Stations | None = None, cfg=None):
        from surgkit.systems.detection.camera import SceneCamera
        from surgkit.systems.detection.scene import ConveyorScene

        if task not in TASKS:
            raise SurgkitError(f"unknown task {task!r}; choose one of {list(TASKS)}", field="--task")
        self.stations = stations or Stations()
        self.state = TaskState(task, self.stations)
        from surgkit.systems.detection.mjcf import ConveyorConfig

        self.scene = ConveyorScene(cfg or ConveyorConfig(timestep_s=LOOP_TIMESTEP_S), extra_world=self.stations.xml())
        self.camera = SceneCamera(self.scene)
        self.arm = Arm(self.scene)
        self.detector = detector
        self.task = task
        cfg = self.scene.cfg
        self.look_xy = np.array([cfg.belt_x_m, 0.0])
        self.look_q = self.arm.camera_q(self.look_xy)
        self.first_view: tuple[np.ndarray, list] | None = None  # the wave's first look, for the still

    def close(self) -> None:
        self.camera.close()

    # -- the belt
    def new_wave(self, rng: np.random.Generator, n_class: int, n_distract: int) -> tuple[list[int], list[int]]:
        """Clear everything, restyle, drop a wave upstream and convey it under the arm.

        :returns: (class objects on the belt, look-alikes on the belt), pool indices.
        """
        sc, cfg = self.scene, self.scene.cfg
        for o in sc.objects:
            sc.park(o.index)
        sc.data.qpos[sc.belt_qpos] = 0.0  # the belt is an endless loop: its slide starts over
        sc.data.qvel[sc.model.jnt_dofadr[sc.model.actuator_trnid[sc.belt_act, 0]]] = 0.0
        sc.restyle(rng)
        self.state.new_wave()
        pool = {n: [o.index for o in sc.objects if o.kind == n] for n in obj.CLASSES + obj.DISTRACTORS}
        if self.task == "stack":
            kinds = [obj.CLASSES.index(n) for n in STACK_ORDER][:n_class]
        else:
            kinds = rng.integers(0, len(obj.CLASSES), n_class).tolist()
        chosen, left = [], {n: list(v) for n, v in pool.items()}
        for c in kinds:
            name = obj.CLASSES[c]
            if left[name]:
                chosen.append(left[name].pop(int(rng.integers(len(left[name])))))
        distract = [int(rng.choice(pool[obj.DISTRACTORS[d]]))
                    for d in rng.choice(len(obj.DISTRACTORS), n_distract, replace=False)]
        order = chosen + distract
        rng.shuffle(order)
        self.drop(rng, order, (self.look_xy[0], self.look_xy[1] - CONVEY_M))
        self.convey(CONVEY_M)
        sc.settle_until_still(max_s=1.0, speed_tol=0.02)
        for k in sc.off_belt():
            sc.park(k)
        sc.forward()
        on = {o.index for o in sc.objects if o.active}
        return [k for k in chosen if k in on], [k for k in distract if k in on]

    def drop(self, rng: np.random.Generator, kinds: list[int], centre_xy, tries: int = 200) -> None:
        """Put objects ``kinds`` upright at random yaw around ``centre_xy``, footprints apart by at
        least :data:`SEPARATION` of their radii (they may touch, not pile up), and settle them.
        An object that finds no room after ``tries`` draws stays parked."""
        sc, cfg = self.scene, self.scene.cfg
        placed: list[tuple[np.ndarray, float]] = []
        for k in kinds:
            o = sc.objects[k]
            r = obj.footprint_radius(o.kind) * o.scale
            half_x = min(SPREAD_M, cfg.belt_width_m / 2 - r - 0.005)
            for _ in range(tries):
                xy = np.array([centre_xy[0] + rng.uniform(-half_x, half_x), centre_xy[1] + rng.uniform(-SPREAD_M, SPREAD_M)])
                if all(np.linalg.norm(xy - p) >= SEPARATION * (r + pr) for p, pr in placed):
                    break
            else:
                continue
            sc.place(k, (xy[0], xy[1], cfg.belt_top_m + 0.001), rng.uniform(-np.pi, np.pi))
            placed.append((xy, r))
        sc.forward()
        sc.settle(0.3)

    def convey(self, distance_m: float, speed: float = 0.2, ramp_s: float = 0.25) -> None:
        """Run the belt ``distance_m`` forward with speed ramps (objects ride by friction), then stop."""
        dt = self.scene.model.opt.timestep
        cruise = max(0.0, distance_m / speed - ramp_s)
        for seg, v0, v1 in ((ramp_s, 0.0, speed), (cruise, speed, speed), (ramp_s, speed, 0.0)):
            n = int(round(seg / dt))
            for i in range(1, n + 1):
                self.scene.run_belt(v0 + (v1 - v0) * i / n)
                self.arm.step()
        self.scene.run_belt(0.0)

    # -- seeing
    def look(self) -> View:
        sc = self.scene
        sc.forward()
        return View(rgb=self.camera.rgb(), depth_m=self.camera.depth(), geometry=self.camera.geometry(),
                    q=sc.joints(), camera=self.camera)

    def detect(self, view: View) -> list[tuple[Any, Any]]:
        """(detection, estimate) pairs of a view: each box located in the base frame."""
        pts = depth_to_base(view.geometry, view.depth_m, view.q, self.scene.arm)
        out = []
        for d in self.detector(view):
            e = locate(pts, view.depth_m, d.box_xyxy, self.scene.cfg.belt_top_m)
            if e is not None:
                out.append((d, e))
        return out

    def choose(self, found: list) -> tuple[Any, Any] | None:
        """The object the task takes next: the highest one (of the next stack level's class)."""
        wanted = self.state.wanted()
        if wanted is not None:
            for c in wanted:
                cands = [f for f in found if f[0].label == c]
                if cands:
                    return max(cands, key=lambda f: (f[1].top_z, f[0].score))
            return None
        return max(found, key=lambda f: (f[1].top_z, f[0].score)) if found else None

    def _nearest_object(self, p: np.ndarray) -> tuple[int, float]:
        best, dist = -1, np.inf
        for o in self.scene.objects:
            if o.active:
                d = float(np.linalg.norm(true_centre(self.scene, o.index) - p))
                if d < dist:
                    best, dist = o.index, d
        return best, dist

    # -- one cycle
    def cycle(self) -> dict | None:
        """One look-pick-place cycle; None when the task finds nothing more to take."""
        sc, arm = self.scene, self.arm
        t0, w0 = sc.time_s, time.perf_counter()
        target = None
        for dy in LOOK_OFFSETS_M:  # the belt's middle first; up- and downstream only when it shows nothing
            arm.move(arm.camera_q(self.look_xy + [0.0, dy]))
            v1 = self.look()
            found = self.detect(v1)
            if self.first_view is None:
                self.first_view = (v1.rgb, [f[0] for f in found])
            target = self.choose(found)
            if target is not None:
                break
        if target is None:
            return None
        # a second look from straight above the target
        arm.move(arm.camera_q(target[1].centre[:2]))
        v2 = self.look()
        near = [(float(np.linalg.norm(e.centre[:2] - target[1].centre[:2])), d, e) for d, e in self.detect(v2)]
        near = [n for n in near if n[0] < MATCH_M]
        if near:  # boxes on the nearest object (within SAME_M of it): the best-scoring decides the class
            d0 = min(n[0] for n in near)
            det, est = max((n for n in near if n[0] <= d0 + SAME_M), key=lambda n: n[1].score)[1:]
        else:
            det, est = target
        dest = self.state.destination(det.label)
        rec: dict[str, Any] = {"label": int(det.label), "score": float(det.score), "second_look": bool(near)}
        sc.forward()
        k_true, dist = self._nearest_object(est.centre)
        err = true_centre(sc, k_true) - est.centre
        rec.update({"nearest": k_true, "nearest_class": int(sc.objects[k_true].class_id), "loc_error_m": dist,
                    "loc_error_xyz_m": err.tolist()})
        if dest is None:  # e.g. a full tray row: leave it
            rec.update({"outcome": "no_destination", "held": None})
            return rec
        try:
            grasp = arm.pick(est.centre[:2], est.contact_z)
        except SurgkitError:  # a location out of the arm's reach (a wild detection)
            rec.update({"outcome": "unreachable", "held": None, "sim_s": sc.time_s - t0,
                        "wall_s": time.perf_counter() - w0})
            return rec
        rec["held"] = grasp["held"]
        if grasp["held"] is None:
            rec.update({"outcome": "grasp_failed", "sim_s": sc.time_s - t0, "wall_s": time.perf_counter() - w0})
            return rec
        hang = grasp["tip_z"] - (est.top_z - est.height)  # its bottom stood on the belt
        arm.place(grasp, est.centre[:2], hang, dest.xy, dest.surface_z)
        self.state.placed(dest, est.height)
        rec.update({"outcome": "released", "dest": dest, "held_class": int(sc.objects[grasp["held"]].class_id),
                    "sim_s": sc.time_s - t0, "wall_s": time.perf_counter() - w0})
        return rec

    def run_wave(self, rng: np.random.Generator, n_class: int, n_distract: int) -> dict:
        """A wave: set up, cycles until done, settle, judge every release."""
        presented, distract = self.new_wave(rng, n_class, n_distract)
        self.first_view = None
        t_setup = self.scene.time_s
        recs = []
        for _ in range(len(presented) + len(distract) + 3):
            r = self.cycle()
            if r is None:
                break
            recs.append(r)
            if r["outcome"] == "no_destination":
                break
        self.arm.move(self.look_q)
        self.arm.wait(0.5)
        self.scene.forward()
        stack_top = self.stations.surface_z_m
        for r in recs:
            if r["outcome"] == "released":
                k = r["held"]
                c = true_centre(self.scene, k)
                ok, e = judge(r["dest"], c, lowest_z(self.scene, k), self.stations.bins_xy[r["dest"].label],
                              support_z=stack_top if r["dest"].kind == "stack" else None)
                if ok and r["dest"].kind == "stack":  # the next level stands on what is really there
                    stack_top = highest_z(self.scene, k)
                r.update({"placed": ok, "place_error_m": e, "correct": ok and r["held_class"] == r["label"]})
                r["dest"] = {"kind": r["dest"].kind, "slot": r["dest"].slot, "name": r["dest"].name,
                             "xy": r["dest"].xy.tolist()}
        return {"presented": presented, "distractors": distract, "records": recs,
                "sim_s": self.scene.time_s - t_setup}


def _stats_mm(v: list[float]) -> dict:
    a = np.asarray(v, float) * 1000.0
    if not a.size:
        return {"median": None, "p95": None, "mean": None, "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean()), "n": int(a.size)}


def report(waves: list[dict], **head: Any) -> dict:
    """The run's figures over every wave (see docs/DETECTION.md, ``sim conveyor``)."""
    recs = [r for w in waves for r in w["records"]]
    presented = [k for w in waves for k in w["presented"]]
    placed_objs = {(i, r["held"]) for i, w in enumerate(waves) for r in w["records"] if r.get("placed")}
    n_obj = len(presented)
    k_ok = sum((i, k) in placed_objs for i, w in enumerate(waves) for k in w["presented"])
    rel = [r for r in recs if r["outcome"] == "released"]
    placed = [r for r in rel if r["placed"]]
    loc = [r for r in recs if r["nearest_class"] >= 0]
    cyc = [r for r in recs if "sim_s" in r]
    lo, hi = wilson_ci(k_ok, n_obj)
    return {
        **head, "n": n_obj, "n_objects": n_obj, "n_distractors": sum(len(w["distractors"]) for w in waves),
        "n_waves": len(waves), "n_cycles": len(cyc),
        "pick_success": k_ok / n_obj if n_obj else None, "pick_success_ci95": [lo, hi],
        "sort_accuracy": sum(r["correct"] for r in placed) / len(placed) if placed else None,
        "n_placed": len(placed),
        "placement_error_mm": _stats_mm([r["place_error_m"] for r in rel]),
        "localisation_error_mm": _stats_mm([r["loc_error_m"] for r in loc]),
        "localisation_xy_error_mm": _stats_mm([float(np.hypot(*r["loc_error_xyz_m"][:2])) for r in loc]),
        "localisation_z_error_mm": _stats_mm([abs(r["loc_error_xyz_m"][2]) for r in loc]),
        "outcomes": {o: sum(r["outcome"] == o for r in recs)
                     for o in ("released", "grasp_failed", "unreachable", "no_destination")},
        "missed_objects": n_obj - len({(i, r["held"]) for i, w in enumerate(waves) for r in w["records"]
                                       if r.get("held") in w["presented"]}),
        "false_picks": sum(r.get("held_class", 0) < 0 for r in rel),
        "misplaced": len(rel) - len(placed),
        "sim_s_per_pick": float(np.mean([r["sim_s"] for r in cyc])) if cyc else None,
        "wall_s_per_pick": float(np.mean([r["wall_s"] for r in cyc])) if cyc else None,
        "picks": [_pick_line(i, r) for i, w in enumerate(waves) for r in w["records"]],
    }


def _pick_line(wave: int, r: dict) -> dict:
    """One cycle, compact, in mm, for the report's ``picks`` list."""
    out = {"wave": wave, "outcome": r["outcome"], "label": obj.CLASSES[r["label"]], "score": round(r["score"], 3),
           "true": obj.CLASSES[r["nearest_class"]] if r["nearest_class"] >= 0 else "look-alike",
           "loc_mm": round(1000 * r["loc_error_m"], 2)}
    if r["outcome"] == "released":
        out.update({"placed": bool(r["placed"]), "correct": bool(r["correct"]),
                    "place_mm": round(1000 * r["place_error_m"], 2), "dest": r["dest"]["name"]})
    return out


def simulate(task: str, n_objects: int, seed: int, checkpoint: str | Path, *, device: str = "cpu",
             video: str | Path | None = None, still: str | Path | None = None, force: bool = False,
             progress: Callable[[int], None] | None = None, distractors: int = 1,
             score_min: float = SCORE_MIN) -> dict:
    """Run ``task`` until ``n_objects`` class objects have come down the belt; the report of :func:`report`.

    :param checkpoint: a ``detector`` run, or ``oracle`` (ground-truth boxes, a reference).
    :param video: mp4 of the first wave; :param still: PNG at the end of the first wave.
    :param distractors: look-alikes per wave (at most).
    :param score_min: the detector's score threshold (the paper's 0.9).
    """
    if task not in TASKS:
        raise SurgkitError(f"unknown task {task!r}; choose one of {list(TASKS)}", field="--task")
    if n_objects < 1:
        raise SurgkitError(f"--objects must be at least 1, got {n_objects}", field="--objects")
    # the detector before the scene: torchvision imported after an EGL context exists crashes on some machines
    detector = make_detector(checkpoint, device=device, score_min=score_min)
    loop = ConveyorLoop(task, detector)
    w0 = time.perf_counter()
    waves, done = [], 0
    rec_video = None
    try:
        if video is not None:
            from surgkit.systems.detection.loop_video import LoopVideo

            rec_video = LoopVideo(loop.camera, video, title=f"{task} ({detector.name if detector.name == 'oracle' else 'detector'})",
                                  force=force)
            loop.arm.on_step = rec_video.tick
        wave = 0
        while done < n_objects:
            rng = np.random.default_rng([int(seed), TASKS.index(task), wave])
            n_class = min(WAVE_CLASS_OBJECTS[task], n_objects - done)
            w = loop.run_wave(rng, n_class, int(rng.integers(0, distractors + 1)))
            if wave == 0:
                if rec_video is not None:
                    rec_video.close()
                    loop.arm.on_step, rec_video = None, None
                if still is not None and loop.first_view is not None:
                    from surgkit.systems.detection.loop_video import write_still

                    write_still(loop.camera, still, loop.first_view[0], loop.first_view[1],
                                f"{task}: wave 1 done", force=force)
            waves.append(w)
            done += max(1, len(w["presented"]))
            wave += 1
            if progress is not None:
                progress(len(w["presented"]))
    finally:
        if rec_video is not None:
            rec_video.close(ok=False)
        loop.close()
    out = report(waves, task=task, detector=detector.name, seed=int(seed), device=device, score_min=score_min,
                 wall_s=time.perf_counter() - w0)
    if video is not None:
        out["video"] = str(video)
    if still is not None:
        out["still"] = str(still)
    return out
