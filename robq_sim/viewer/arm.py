"""The arm's 3-D scene under ``world/`` (metres, z up), logged batch by batch: the run's robot posed
by forward kinematics, the tracker, the tool's points and trails, the magnified feasible
set, and ``world/tool/closeup``, a frame that follows the estimate in micrometres."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import NDArray

from robq_sim.arrays import Array
from robq_sim.errors import InputError
from robq_sim.viewer.rows import AxisRows, align, column, family, per_step
from robq_sim.viewer.series import (
    BOUND_COLOR,
    ESTIMATE_COLOR,
    MEASURED_COLOR,
    TRUE_COLOR,
    Extents,
    Series,
    axis_color,
    send_points,
    send_series,
    times,
)

__all__ = ["ARM_AXES", "ArmScene", "auto_feasible_set_scale"]


ARM_AXES = ("X", "Y", "Z")
ARM_REQUIRED = ("qpos_0", "tracker_r_mm")
#: Column families (``<name>_0..2``, m) giving the point the axis states are deviations
#: from, first match per row: a path's moving reference, then the waypoint setpoint.
ORIGIN_FAMILIES = ("reference", "setpoint")
_MM = 1e-3  # m per mm
_UM_PER_MM = 1000.0
_TARGET_SET_M = 0.16  # auto feasible-set scale: magnified box at most ~16 cm across
#: Half-size (m) of the floor patch drawn under the robot (the scene's plane is 2 m x 2 m).
FLOOR_HALF_M = 0.45
#: Length (um) of the close-up's arrow towards the tracker.
_BEAM_ARROW_UM = 60.0


def _nice_floor(v: float) -> float:
    """Largest value on the 1-2-5 ladder <= v (v > 0)."""
    e = math.floor(math.log10(v))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**e <= v * (1 + 1e-12):
            return m * 10.0**e
    return 10.0**e


def auto_feasible_set_scale(P00_mm2: Array, target_m: float = _TARGET_SET_M) -> float:
    """Magnification (1-2-5 ladder, >= 1) that makes the median magnified position box
    (half-widths sqrt(P_0_0) per axis) at most about ``target_m`` across its diagonal.
    ``P00_mm2`` (N, 3): P_0_0 of the X, Y, Z axes (mm^2) at the steps to consider (the
    recording uses the first step after the prior, k = 1)."""
    h = np.sqrt(np.clip(np.asarray(P00_mm2, dtype=float), 0.0, None)) * _MM * math.sqrt(3.0)
    h = h[np.isfinite(h)]
    if h.size == 0 or float(np.median(h)) <= 0.0:
        return 1.0
    return max(1.0, _nice_floor(target_m / (2.0 * float(np.median(h)))))


def _quat_xyzw(wxyz: Array) -> Array:
    """MuJoCo wxyz (..., 4) -> Rerun xyzw (..., 4)."""
    q = np.asarray(wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def _vertex_normals(v: Array, f: NDArray[np.int32]) -> Array:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for j in range(3):
        np.add.at(vn, f[:, j], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


def _geom_archetype(model: Any, g: int) -> Any:
    """The Rerun archetype drawing geom g in its own frame (None for unsupported types)."""
    import mujoco

    gt = int(model.geom_type[g])
    size = np.asarray(model.geom_size[g], dtype=float)
    rgba = np.asarray(model.geom_rgba[g], dtype=float)
    T = mujoco.mjtGeom
    if gt == int(T.mjGEOM_MESH):
        if np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
            rgba = np.array([0.72, 0.75, 0.80, 1.0])
        mid = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        fa, fnum = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        v = np.asarray(model.mesh_vert[va:va + vn], dtype=np.float32)
        f = np.asarray(model.mesh_face[fa:fa + fnum], dtype=np.int32)
        return rr.Mesh3D(vertex_positions=v, triangle_indices=f.astype(np.uint32),
                         vertex_normals=_vertex_normals(v.astype(float), f).astype(np.float32),
                         albedo_factor=rgba)
    color = (rgba * 255).astype(np.uint8)
    if gt == int(T.mjGEOM_PLANE):  # a small, faint patch: the tool is what the view is about
        return rr.Boxes3D(half_sizes=[[FLOOR_HALF_M, FLOOR_HALF_M, 0.0005]],
                          centers=[[0, 0, -0.0005]], colors=[(150, 155, 165)],
                          fill_mode=rr.components.FillMode.MajorWireframe)
    if gt == int(T.mjGEOM_BOX):
        return rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if gt == int(T.mjGEOM_SPHERE):
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[color], fill_mode="solid")
    if gt == int(T.mjGEOM_ELLIPSOID):
        return rr.Ellipsoids3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if gt == int(T.mjGEOM_CYLINDER):
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color],
                              fill_mode="solid")
    if gt == int(T.mjGEOM_CAPSULE):
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color],
                             translations=[[0, 0, -size[1]]])
    return None


_LABEL = re.compile(r"(?P<name>[\w-]+)(?: \(inertias (?P<inertias>\w+)\))?")


def robot_model(summary: dict[str, Any]) -> Any:
    """The MuJoCo model of the run's robot, to draw it with: the robot the summary's
    ``arm.config.robot`` names (:meth:`robq_sim.robots.Robot.label`: a registered robot,
    with its inertia source; or a user's URDF / MJCF, rebuilt from the run's scenario
    file), else the shipped UR5 scene (the inverse-dynamics arm).

    Raises
    ------
    InputError
        A robot the summary names that is neither registered nor rebuildable from the
        run's scenario file (one line naming it).
    """
    import mujoco

    from robq_sim.plants.arm_model import scene_path
    from robq_sim.robots import ROBOTS, get_robot

    arm = summary.get("arm", {})
    cfg = arm.get("config") if isinstance(arm, dict) else None
    label = cfg.get("robot") if isinstance(cfg, dict) else None
    if not isinstance(label, str):
        return mujoco.MjModel.from_xml_path(str(scene_path()))
    match = _LABEL.fullmatch(label)
    if match is not None and match["name"] in ROBOTS:
        return get_robot(match["name"], match["inertias"]).model()
    source = str(summary.get("scenario_source", ""))
    if label.startswith(("urdf ", "mjcf ")) and source and not source.startswith("builtin:"):
        from robq_sim.robots import robot_from_arm
        from robq_sim.scenarios import load_scenario

        sc = load_scenario(source, overrides=(summary.get("overrides") or {}).get("set", {}))
        return robot_from_arm(sc.arm, base_dir=Path(source).parent).model()
    raise InputError(f"arm summary: expected a registered robot {sorted(ROBOTS)} or a user's "
                     f"URDF / MJCF with its scenario file, found robot {label!r} "
                     f"(scenario {source!r})")


class ArmScene:
    """The 3-D scene of an arm run. ``columns``: the table's column names (checked here);
    ``summary["arm"]`` gives the setpoint and the tracker position (m)."""

    def __init__(self, summary: dict[str, Any], columns: Sequence[str], axis_names: Sequence[str],
                 *, trail_steps: int, extents: Extents | None = None) -> None:
        import mujoco

        from robq_sim.plants.arm_model import TRACKER_BODY

        missing = [c for c in ARM_REQUIRED if c not in columns]
        if missing:
            raise InputError(f"arm trajectory table: expected columns {list(ARM_REQUIRED)}, "
                             f"missing {missing}")
        arm = summary.get("arm")
        if not isinstance(arm, dict) or "setpoint_m" not in arm:
            raise InputError("arm summary: expected an 'arm' entry with 'setpoint_m', "
                             f"found {sorted(arm) if isinstance(arm, dict) else arm!r}")
        if list(axis_names) != list(ARM_AXES):
            raise InputError(f"arm trajectory table: expected the axes {list(ARM_AXES)}, "
                             f"found {list(axis_names)}")
        self.model = robot_model(summary)
        self.data = mujoco.MjData(self.model)
        self.qcols = family(columns, "qpos")
        if len(self.qcols) != self.model.nq:
            raise InputError(f"arm trajectory table: expected {self.model.nq} qpos_i columns "
                             f"for the scene's nq, found {len(self.qcols)}")
        self.tracker_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, TRACKER_BODY)
        self.setpoint = np.asarray(arm["setpoint_m"], dtype=float).reshape(3)
        self.tracker_pos = np.asarray(arm.get("tracker_position_m",
                                              self.model.body_pos[self.tracker_id]),
                                      dtype=float).reshape(3)
        self.trail_steps = trail_steps
        self.extents = extents
        mujoco.mj_kinematics(self.model, self.data)
        self.base_pos = np.asarray(self.data.xpos[1], dtype=float).copy()  # the first body
        self.scale: float | None = None
        self.moving: list[str] = []
        self._trail: dict[str, Array] = {key: np.zeros((0, 3)) for key in ("true", "estimate", "measured")}
        self.tracker_series = {
            a: (Series(f"signals/{a}/tracker_error_um", f"{a} tracker error y - x (um)", axis_color(a)),
                Series(f"signals/{a}/tracker_error_um_bound_plus", "+r (um)", BOUND_COLOR, 1.0),
                Series(f"signals/{a}/tracker_error_um_bound_minus", "-r (um)", BOUND_COLOR, 1.0))
            for a in ARM_AXES}

    # ------------------------------------------------------------------ static

    def _body_entity(self, b: int) -> str:
        if b == self.tracker_id:
            return "world/tracker"
        return f"world/robot/{self.model.body(b).name or f'body_{b}'}"

    def log_static(self, rec: rr.RecordingStream) -> None:
        import mujoco

        model, data = self.model, self.data
        mujoco.mj_kinematics(model, data)  # home pose, for the welded bodies
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for b in range(1, model.nbody):
            ent = self._body_entity(b)
            if b == self.tracker_id:
                rec.log(ent, rr.Transform3D(translation=self.tracker_pos,
                                            quaternion=_quat_xyzw(data.xquat[b])), static=True)
            elif int(model.body_weldid[b]) == 0:
                rec.log(ent, rr.Transform3D(translation=data.xpos[b],
                                            quaternion=_quat_xyzw(data.xquat[b])), static=True)
            else:
                self.moving.append(ent)
        for g in range(model.ngeom):
            if int(model.geom_group[g]) >= 3:  # collision geoms: hidden, as in MuJoCo's viewers
                continue
            arch = _geom_archetype(model, g)
            if arch is None:
                continue
            b = int(model.geom_bodyid[g])
            ent = "world/floor" if b == 0 else f"{self._body_entity(b)}/{model.geom(g).name or f'geom_{g}'}"
            rec.log(ent, rr.Transform3D(translation=model.geom_pos[g],
                                        quaternion=_quat_xyzw(model.geom_quat[g])), static=True)
            rec.log(ent, arch, static=True)
        colors = {"true": TRUE_COLOR, "estimate": ESTIMATE_COLOR, "measured": MEASURED_COLOR}
        for key, col in colors.items():
            rec.log(f"world/tool/{key}", rr.Points3D.from_fields(
                colors=[col], radii=[rr.Radius.ui_points(5.0)]), static=True)
            rec.log(f"world/tool/{key}/trail", rr.LineStrips3D.from_fields(
                colors=[col], radii=[rr.Radius.ui_points(2.0)]), static=True)
        rec.log("world/tool/tracker_beam", rr.LineStrips3D.from_fields(
            colors=[(250, 60, 60, 120)], radii=[rr.Radius.ui_points(0.7)]), static=True)
        rec.log("world/tool/feasible_set", rr.Boxes3D.from_fields(
            colors=[(*ESTIMATE_COLOR, 70)], radii=[rr.Radius.ui_points(1.0)],
            fill_mode=rr.components.FillMode.TransparentFillMajorWireframe), static=True)
        # close-up frame: children in um about the estimate, the same scale on every axis
        cu = "world/tool/closeup"
        rec.log(f"{cu}/feasible_set", rr.Boxes3D.from_fields(
            colors=[(*ESTIMATE_COLOR, 60)], radii=[rr.Radius.ui_points(1.5)],
            labels=["feasible set"], show_labels=True,
            fill_mode=rr.components.FillMode.TransparentFillMajorWireframe), static=True)
        rec.log(f"{cu}/tracker_bound", rr.Boxes3D.from_fields(
            colors=[(*MEASURED_COLOR, 140)], radii=[rr.Radius.ui_points(0.7)],
            fill_mode=rr.components.FillMode.MajorWireframe), static=True)
        rec.log(f"{cu}/estimate", rr.Points3D([[0.0, 0.0, 0.0]], colors=[ESTIMATE_COLOR],
                                              radii=[rr.Radius.ui_points(5.0)],
                                              labels=["estimate"], show_labels=True), static=True)
        rec.log(f"{cu}/true", rr.Points3D.from_fields(colors=[TRUE_COLOR],
                                                      radii=[rr.Radius.ui_points(6.0)],
                                                      labels=["true"], show_labels=True), static=True)
        rec.log(f"{cu}/measured", rr.Points3D.from_fields(colors=[MEASURED_COLOR],
                                                          radii=[rr.Radius.ui_points(5.0)],
                                                          labels=["measured"], show_labels=True),
                static=True)
        d = self.tracker_pos - self.setpoint
        u = d / np.linalg.norm(d)
        rec.log(f"{cu}/to_tracker", rr.Arrows3D(  # outside the box, towards the tracker
            origins=[_BEAM_ARROW_UM * u], vectors=[_BEAM_ARROW_UM * u],
            colors=[(250, 60, 60)], radii=[rr.Radius.ui_points(1.0)], labels=["to tracker"],
            show_labels=True), static=True)
        for series in self.tracker_series.values():
            for sr in series:
                sr.style(rec)

    # ------------------------------------------------------------------ per batch

    def _trails(self, key: str, p_ok: Array) -> list[Array]:
        """Strips of the last ``trail_steps`` positions ending at each row of ``p_ok``, the
        earlier batches included."""
        hist = self._trail[key]
        full = np.concatenate([hist, p_ok], axis=0)
        h, T = len(hist), self.trail_steps
        strips = [full[max(0, h + i - T + 1):h + i + 1] for i in range(len(p_ok))]
        self._trail[key] = full[len(full) - (T - 1):] if T > 1 else full[:0]
        return strips

    def _origin(self, table: pa.Table, sel: NDArray[np.bool_], order: NDArray[np.int64]) -> Array:
        """(N, 3) m per step: the point the axis states are deviations from (the tool is at
        origin + x_0 / 1000): the moving reference where the row has one, else the
        setpoint of the row, else the summary's setpoint."""
        origin = np.tile(self.setpoint, (len(order), 1))
        names = set(table.column_names)
        for fam in ORIGIN_FAMILIES[::-1]:  # the first family wins where it is finite
            cols = [f"{fam}_{i}" for i in range(3)]
            if not names.issuperset(cols):
                continue
            v = np.stack([column(table, c, sel) for c in cols], axis=1)[order]
            ok = np.all(np.isfinite(v), axis=1)
            origin[ok] = v[ok]
        return origin

    def tool_points(self, table: pa.Table) -> Array:
        """(N, 3) m: the point the axis states are measured from at each step of ``table``
        (a path's reference, else the setpoint): where the tool is, to the filter's error."""
        _, _, sel, order = per_step(table, ARM_AXES[0])
        return self._origin(table, sel, order)

    def write(self, rec: rr.RecordingStream, table: pa.Table, axes: list[AxisRows]) -> None:
        import mujoco

        assert self.scale is not None
        k, t, sel, order = per_step(table, ARM_AXES[0])
        N = len(k)
        if N == 0:
            return
        qpos = np.stack([column(table, c, sel) for c in self.qcols], axis=1)[order]
        r_mm = column(table, "tracker_r_mm", sel)[order]
        origin = self._origin(table, sel, order)
        model, data = self.model, self.data
        moving_ids = [b for b in range(1, model.nbody)
                      if self._body_entity(b) in self.moving]
        xpos = np.empty((N, len(moving_ids), 3))
        xquat = np.empty((N, len(moving_ids), 4))
        for i in range(N):
            data.qpos[:] = qpos[i]
            mujoco.mj_kinematics(model, data)
            xpos[i], xquat[i] = data.xpos[moving_ids], data.xquat[moving_ids]
        for j, b in enumerate(moving_ids):
            rec.send_columns(self._body_entity(b), indexes=times(k, t), columns=rr.Transform3D.columns(
                translation=xpos[:, j], quaternion=_quat_xyzw(xquat[:, j])))

        def stacked(field: str) -> Array:  # (N, 3): component 0 of every axis, on the steps k
            return np.stack([align(k, ax.k, getattr(ax, field)[:, 0]) for ax in axes], axis=1)

        dev = {"true": stacked("x"), "estimate": stacked("xhat"), "measured": stacked("y")}
        P00 = np.stack([align(k, ax.k, ax.P[:, 0, 0]) for ax in axes], axis=1)
        pos = {key: origin + d * _MM for key, d in dev.items()}
        for key, p in pos.items():
            ok = np.all(np.isfinite(p), axis=1)
            send_points(rec, f"world/tool/{key}", k, t, p, rr.Points3D)
            if np.any(ok):
                strips = self._trails(key, p[ok])
                rec.send_columns(f"world/tool/{key}/trail", indexes=times(k[ok], t[ok]),
                                 columns=rr.LineStrips3D.columns(strips=strips).partition(
                                     np.ones(len(strips), int)))
        okm = np.all(np.isfinite(pos["measured"]), axis=1)
        if np.any(okm):
            beams = [np.stack([self.tracker_pos, q]) for q in pos["measured"][okm]]
            rec.send_columns("world/tool/tracker_beam", indexes=times(k[okm], t[okm]),
                             columns=rr.LineStrips3D.columns(strips=beams).partition(
                                 np.ones(len(beams), int)))
        half_mm = np.sqrt(np.clip(P00, 0.0, None))
        ok = np.all(np.isfinite(half_mm), axis=1) & np.all(np.isfinite(pos["estimate"]), axis=1)
        if np.any(ok):
            rec.send_columns("world/tool/feasible_set", indexes=times(k[ok], t[ok]),
                             columns=rr.Boxes3D.columns(centers=pos["estimate"][ok],
                                                        half_sizes=self.scale * half_mm[ok] * _MM))
        self._write_closeup(rec, k, t, pos["estimate"], dev, half_mm, r_mm)
        for ax in axes:  # tracker error per axis: y - x_0 with +-r, in um
            r_ax = align(ax.k, k, r_mm)  # r on this loop's steps
            err = (ax.y[:, 0] - ax.x[:, 0]) * _UM_PER_MM if ax.y.shape[1] else np.full(len(ax.k), np.nan)
            bnd = np.where(np.isfinite(err), r_ax * _UM_PER_MM, np.nan)
            err_s, plus, minus = self.tracker_series[ax.name]
            send_series(rec, err_s.path, ax.k, ax.t, err, self.extents)
            send_series(rec, plus.path, ax.k, ax.t, bnd, self.extents)
            send_series(rec, minus.path, ax.k, ax.t, -bnd, self.extents)

    def _write_closeup(self, rec: rr.RecordingStream, k: NDArray[np.int64], t: Array,
                       est_m: Array, dev: dict[str, Array], half_mm: Array, r_mm: Array) -> None:
        """``world/tool/closeup``: translation the estimate (m), scale 1e-6, so its children
        are in um about the estimate: the box of the position intervals, the true and the
        measured point, and the tracker's bound box +-r about the reading."""
        cu = "world/tool/closeup"
        ok = np.all(np.isfinite(est_m), axis=1)
        if not np.any(ok):
            return
        rec.send_columns(cu, indexes=times(k[ok], t[ok]), columns=rr.Transform3D.columns(
            translation=est_m[ok], scale=np.full((int(ok.sum()), 3), 1e-6)))
        okh = ok & np.all(np.isfinite(half_mm), axis=1)
        if np.any(okh):
            rec.send_columns(f"{cu}/feasible_set", indexes=times(k[okh], t[okh]),
                             columns=rr.Boxes3D.columns(half_sizes=half_mm[okh] * _UM_PER_MM))
        rel_true = (dev["true"] - dev["estimate"]) * _UM_PER_MM
        rel_meas = (dev["measured"] - dev["estimate"]) * _UM_PER_MM
        send_points(rec, f"{cu}/true", k, t, rel_true, rr.Points3D)
        send_points(rec, f"{cu}/measured", k, t, rel_meas, rr.Points3D)
        okm = np.all(np.isfinite(rel_meas), axis=1) & np.isfinite(r_mm)
        if np.any(okm):
            rec.send_columns(f"{cu}/tracker_bound", indexes=times(k[okm], t[okm]),
                             columns=rr.Boxes3D.columns(
                                 centers=rel_meas[okm],
                                 half_sizes=np.repeat(r_mm[okm, None] * _UM_PER_MM, 3, axis=1)))

