"""The Rerun recording of an experiment (``recording.rrd`` in its output folder), written by the coordinator, and
of a reward surface (``surface.rrd``, :func:`write_surface`).

Entities and timelines:

* ``/learning/<space>/mean``, ``.../upper``, ``.../lower``: mean best-so-far reward over the runs and the
  +-standard-error band, on the ``episode`` timeline, logged once every run of the space has reached the episode;
* ``/learning/<space>/runs/<r>``: each run's best-so-far curve (hidden by default, toggle it in the viewer);
* ``/service/episodes_per_second``, ``/service/live_workers``: on the ``elapsed`` timeline [s];
* ``/scene/...``: the problem's geometry (via points with their times, obstacles as spheres of their penalty
  radius, start and goal frames, the pendulum bob and its target), static;
* ``/robot-<space>/...``: the robot (URDF with meshes), animated on the ``step`` timeline along the best episode of
  the space so far, and ``/scene/paths/<space>``: that episode's end-effector path, in the space's colour; both are
  logged again (at the ``episode`` of the improvement) whenever a run of the space finds a better episode, from the
  trajectory its evaluation returned (see :meth:`approxik.Problem.trajectory`), with what the problem draws
  at the end of it (:meth:`approxik.Problem.final_scene`, e.g. pouring's marbles and bottle);
* ``/log``: text events (improvements).

The default blueprint shows the learning curves and the 3D view side by side.
"""
from __future__ import annotations

import logging
import os
import tempfile
from urllib.parse import urlparse

import numpy as np

import approxik
from approxik.analysis import sem
from approxik.rotations import matrix_from_quaternion
from protocol.session import tcp_reachable

__all__ = ["SPACE_COLORS", "Recorder", "next_segment", "visual_urdf", "write_surface"]

log = logging.getLogger("approxik.recording")

SPACE_COLORS = {"joint": (31, 119, 180), "cartesian-approx": (44, 160, 44), "cartesian-exact": (214, 39, 40)}
APP_ID = "approxik"


def next_segment(path):
    """The next free segment file of a recording (``recording.2.rrd`` after ``recording.rrd``, ...)."""
    base, ext = os.path.splitext(path)
    k = 2
    while os.path.exists(f"{base}.{k}{ext}"):
        k += 1
    return f"{base}.{k}{ext}"


def _viewer_reachable(url, timeout=3.0):
    """Whether something accepts TCP connections at the host and port of a ``rerun+http://HOST:PORT/...`` URL."""
    parsed = urlparse(url.replace("rerun+", "", 1))
    return tcp_reachable(parsed.hostname or "127.0.0.1", parsed.port or 9876, timeout)


def viewer_executable():
    """The Rerun viewer of the installed rerun-sdk (the binary inside its ``rerun_cli`` package), None to let rerun
    look for ``rerun`` on PATH.
    """
    try:
        import rerun_cli

        path = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
        return path if os.access(path, os.X_OK) else None
    except ImportError:  # pragma: no cover - another rerun-sdk layout
        return None


def visual_urdf(robot=None):
    """A URDF with meshes for displaying ``robot`` (an :class:`approxik.Robot`; default the iiwa 14): for the
    iiwa pybullet_data's KUKA iiwa (same kinematics as the shipped model, with meshes), or the shipped URDF
    (cylinders) when pybullet_data is missing; for another robot read from a file that file. Returns (path, joint
    names in chain order); path None for a robot given as URDF text (see :meth:`Recorder._log_robots`).
    """
    if robot is not None and robot.urdf_path != approxik.IIWA14_URDF:
        return (None if robot.urdf_text is not None else robot.urdf_path), list(robot.joint_names)
    try:
        import pybullet_data

        path = os.path.join(pybullet_data.getDataPath(), "kuka_iiwa", "model.urdf")
        if os.path.isfile(path):
            return path, [f"lbr_iiwa_joint_{i}" for i in range(1, 8)]
    except ImportError:  # pragma: no cover
        pass
    return approxik.IIWA14_URDF, [f"joint_{i}" for i in range(1, 8)]


class Recorder:
    """Writes the recording of one experiment.

    Parameters
    ----------
    path : str
        The ``.rrd`` file.
    experiment : coordinator.experiment.ExperimentJob
    viewer : bool
        Also spawn a Rerun viewer and stream to it.
    connect : str, optional
        Also stream to a running viewer at this gRPC URL (e.g. ``rerun+http://127.0.0.1:9876/proxy``).
    """

    def __init__(self, path, experiment, viewer=False, connect=None, elapsed_offset=0.0):
        import rerun as rr  # here, not at the top: it takes about half a second and most commands never record

        self.rr = rr
        self.experiment = experiment
        self.config = experiment.config
        self.rec = rr.RecordingStream(APP_ID, recording_id=f"{experiment.id}")
        self.path = path
        self.elapsed_offset = float(elapsed_offset)
        blueprint = self.blueprint()
        sinks = [rr.FileSink(path)]
        if connect:
            if _viewer_reachable(connect):
                sinks.append(rr.GrpcSink(connect))
            else:
                log.warning("no Rerun viewer answers at %s; writing %s only", connect, path)
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        if viewer:
            try:
                self.rec.spawn(connect=False, default_blueprint=blueprint, executable_path=viewer_executable())
                sinks.append(rr.GrpcSink())
                self.rec.set_sinks(*sinks, default_blueprint=blueprint)
            except Exception as exc:  # no display, no viewer binary: the file is still written
                log.warning("could not spawn a Rerun viewer (%s); writing %s only", exc, path)
        self.best = {s: -np.inf for s in self.config.spaces}
        self._band_done = {s: 0 for s in self.config.spaces}
        self._joints = {}
        self._log_static()

    # -- layout and static content --------------------------------------------------------------------------------
    def blueprint(self):
        """The viewer layout: learning curves, the scene with the robots, the service's rates."""
        import rerun.blueprint as rrb

        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="/learning", name="Learning curves (best so far)"),
                    rrb.TimeSeriesView(origin="/service", name="Service"),
                    row_shares=[3, 1],
                ),
                rrb.Spatial3DView(origin="/", contents=["+ /scene/**", "+ /robot-*/**", "+ /tf_static"],
                                  name="Best episodes"),
                column_shares=[1, 1],
            ),
            collapse_panels=True,
        )

    def _log_static(self):
        rr, rec = self.rr, self.rec
        for space in self.config.spaces:
            color = SPACE_COLORS.get(space, (128, 128, 128))
            rec.log(f"/learning/{space}/mean", rr.SeriesLines(colors=[color], names=f"{space} mean", widths=2.5),
                    static=True)
            for side in ("upper", "lower"):
                rec.log(f"/learning/{space}/{side}",
                        rr.SeriesLines(colors=[color + (90,)], names=f"{space} {side} s.e.m.", widths=1.0),
                        static=True)
            for run in range(self.config.runs):
                rec.log(f"/learning/{space}/runs/{run}",
                        rr.SeriesLines(colors=[color + (60,)], names=f"{space} run {run}", widths=0.5,
                                       visible_series=[False]), static=True)
        rec.log("/service/episodes_per_second", rr.SeriesLines(names="episodes/s"), static=True)
        rec.log("/service/live_workers", rr.SeriesLines(names="live workers"), static=True)
        self._log_scene()
        self._log_robots()

    def _log_frame(self, path, pose, label):
        rr = self.rr
        axes = np.eye(3) * 0.08
        R = np.empty((3, 3))
        matrix_from_quaternion(np.asarray(pose[3:], dtype=np.float64) / np.linalg.norm(pose[3:]), R)
        self.rec.log(path, rr.Arrows3D(origins=np.tile(pose[:3], (3, 1)), vectors=(R @ axes).T,
                                       colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)],
                                       labels=[label, "", ""]), static=True)

    def _archetype(self, item, color=None):
        """The Rerun archetype of one plain-data scene item (:func:`approxik.problems._kinematic.scene_item`)."""
        rr = self.rr
        kind = item["kind"]
        color = [item["color"] if item["color"] is not None else color or (128, 128, 128)]
        if kind == "points":
            return rr.Points3D(item["positions"], radii=item["radius"], colors=color, labels=item.get("labels"))
        if kind == "spheres":
            r = item["radius"]
            return rr.Ellipsoids3D(centers=item["centers"], half_sizes=[[r, r, r]] * len(item["centers"]),
                                   colors=color, fill_mode="solid")
        if kind == "boxes":
            return rr.Boxes3D(centers=item["centers"], half_sizes=item["half_sizes"], colors=color,
                              fill_mode="solid")
        if kind == "cylinders":
            quaternions = [rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]]) for q in item.get("quaternions", ())]
            return rr.Cylinders3D(centers=item["centers"], lengths=item["lengths"], radii=item["radii"],
                                  colors=color, fill_mode="solid", quaternions=quaternions or None)
        raise ValueError(f"Unknown scene item kind {kind!r}; expected points, spheres, boxes or cylinders")

    def _log_scene(self):
        problem = next(iter(self.experiment.problems.values()))
        self._log_frame("/scene/start", problem.start.x0, "start")
        self._log_frame("/scene/goal", problem.start.goal, "goal")
        for item in problem.scene():  # the problem's own plain-data scene
            self.rec.log(f"/scene/{item['name']}", self._archetype(item), static=True)

    def _log_robots(self):
        robot = next(iter(self.experiment.problems.values())).robot
        path, names = visual_urdf(robot)
        if path is None:  # a URDF that travelled as text (meshes it names by relative path are not found)
            text = robot.urdf_text
        else:
            with open(path, encoding="utf-8") as f:
                text = f.read()
            if "package://" not in text:
                self._log_robot_tree(path, names)
                return
            # ROS package URIs (pybullet_data's Panda): Rerun resolves them only through ROS_PACKAGE_PATH
            text = text.replace("package://", os.path.dirname(os.path.abspath(path)) + os.sep)
        # Rerun reads URDFs from files
        with tempfile.TemporaryDirectory(prefix="approxik-urdf-") as folder:
            copy = os.path.join(folder, os.path.basename(robot.urdf_path) or "robot.urdf")
            with open(copy, "w", encoding="utf-8") as f:
                f.write(text)
            self._log_robot_tree(copy, names)

    def _log_robot_tree(self, path, names):
        rr, rec = self.rr, self.rec
        for space in self.config.spaces:
            try:
                tree = rr.urdf.UrdfTree.from_file_path(path, entity_path_prefix=f"robot-{space}",
                                                       frame_prefix=f"{space}/")
                log_tree = getattr(tree, "log_to_recording", None) or tree.log_urdf_to_recording  # renamed in 0.46
                log_tree(rec)
                joints = {j.name: j for j in tree.joints()}
                self._joints[space] = [joints[n] for n in names]
            except Exception as exc:  # a viewer-side nicety: never let it stop an experiment
                log.warning("could not log the robot URDF: %s", exc)

    # -- during the experiment ------------------------------------------------------------------------------------
    def generation(self, space, run, generation, best_so_far):
        """A run completed a generation: its best-so-far curve (one value per episode of the generation)."""
        rr = self.rr
        eps = generation * self.config.popsize + np.arange(1, len(best_so_far) + 1)
        self.rec.send_columns(f"/learning/{space}/runs/{run}", indexes=[rr.TimeColumn("episode", sequence=eps)],
                              columns=rr.Scalars.columns(scalars=np.asarray(best_so_far, dtype=np.float64)))
        self._band(space)

    def _band(self, space):
        """Mean and standard error over the runs for the episodes every run of ``space`` has reached."""
        runs = [st for (s, _), st in self.experiment.runs.items() if s == space]
        reached = min(len(st.history) for st in runs)
        start = self._band_done[space]
        if reached <= start:
            return
        curves = np.array([np.maximum.accumulate(st.history[:reached]) for st in runs])[:, start:reached]
        mean = curves.mean(axis=0)
        err = np.array([sem(curves[:, i]) for i in range(curves.shape[1])])
        idx = [self.rr.TimeColumn("episode", sequence=np.arange(start + 1, reached + 1))]
        for name, values in (("mean", mean), ("upper", mean + err), ("lower", mean - err)):
            self.rec.send_columns(f"/learning/{space}/{name}", indexes=idx,
                                  columns=self.rr.Scalars.columns(scalars=values))
        self._band_done[space] = reached

    def improved(self, space, run, episode, reward, trajectory):
        """A new best episode of ``space``: its end-effector path and the robot along it, from the ``trajectory``
        its evaluation returned (:meth:`approxik.Problem.trajectory`) and what the problem draws at its end; only
        the text event without one.
        """
        rr, rec = self.rr, self.rec
        self.best[space] = reward
        rec.set_time("episode", sequence=int(episode))
        rec.log("/log", rr.TextLog(f"{space} run {run} episode {episode}: best {reward:.6g}", level="INFO"))
        if not trajectory:  # e.g. an episode that failed every attempt
            rec.reset_time()
            return
        color = SPACE_COLORS.get(space, (128, 128, 128))
        rec.log(f"/scene/paths/{space}", rr.LineStrips3D([trajectory["positions"]], colors=[color], radii=0.004,
                                                          labels=[f"{space}: {reward:.4g}"]))
        joints = trajectory["joints"]
        # what the problem draws at the end of the episode (pouring: the marbles and the bottle)
        try:
            final = self.experiment.problems[space].final_scene(trajectory)
        except (KeyError, IndexError, ValueError) as exc:  # a trajectory without what the problem draws
            log.warning("could not draw the end of the best %s episode: %s", space, exc)
            final = []
        for item in final:
            rec.log(f"/scene/{item['name']}/{space}", self._archetype(item, color))
        robot = self._joints.get(space)
        if robot:
            steps = np.arange(len(joints))
            for k, joint in enumerate(robot):
                rec.send_columns(f"/robot-{space}/joint_transforms",
                                 indexes=[rr.TimeColumn("step", sequence=steps)],
                                 columns=joint.compute_transform_columns(joints[:, k].tolist(), clamp=False))
        rec.reset_time()

    def catch_up(self):
        """Continue after a resume: what the earlier processes recorded is in the earlier files, log only new data."""
        for space in self.config.spaces:
            runs = [st for (s, _), st in self.experiment.runs.items() if s == space]
            self._band_done[space] = min(len(st.history) for st in runs)
            self.best[space] = max(st.best_reward for st in runs)

    def service(self, elapsed, episodes_per_second, live_workers):
        """Throughput and live workers at ``elapsed`` seconds of this process (continuing earlier processes')."""
        rr, rec = self.rr, self.rec
        rec.set_time("elapsed", duration=self.elapsed_offset + float(elapsed))
        rec.log("/service/episodes_per_second", rr.Scalars(float(episodes_per_second)))
        rec.log("/service/live_workers", rr.Scalars(float(live_workers)))
        rec.reset_time()

    def close(self):
        """Flush and close every sink; a failing live connection is logged, never raised (the file is kept)."""
        try:
            self.rec.flush(timeout_sec=10.0)
        except Exception as exc:  # e.g. the viewer went away: the file sink has been flushed before the error
            log.warning("the live Rerun connection failed (%s); %s is written", exc, self.path)
        try:
            self.rec.disconnect()
        except Exception as exc:  # pragma: no cover - rerun raises only for broken sinks
            log.warning("closing the Rerun recording failed (%s)", exc)


def write_surface(path, problem, weight_index, offsets, rewards):
    """The recording of a reward surface (``surface.rrd``): reward vs offset of one weight, one series per space,
    on the ``offset_index`` timeline.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    rec = rr.RecordingStream(APP_ID, recording_id=f"surface-{problem}-{weight_index}")
    rec.save(path, default_blueprint=rrb.Blueprint(rrb.TimeSeriesView(origin="/surface", name="Reward surface")))
    idx = [rr.TimeColumn("offset_index", sequence=np.arange(len(offsets)))]
    rec.send_columns("/surface/offset", indexes=idx, columns=rr.Scalars.columns(scalars=offsets))
    for s, r in rewards.items():
        rec.log(f"/surface/reward/{s}", rr.SeriesLines(colors=[SPACE_COLORS.get(s, (128, 128, 128))], names=s),
                static=True)
        rec.send_columns(f"/surface/reward/{s}", indexes=idx, columns=rr.Scalars.columns(scalars=r))
    rec.flush()
    rec.disconnect()
