"""Rerun recordings of finished runs, built post hoc from the trajectory table and summary.

Nothing here touches the closed loop: a recording is made from ``trajectory.parquet`` and
``summary.json`` after the run, so a run without a recording costs nothing extra.

Entity tree (units in brackets; "per step" = one row per control step k on the timelines
``step`` (sequence, k) and ``sim_time`` (duration, t s)):

* ``info``: TextDocument (static), what the recording shows and its display scales.
* Arm runs (``summary["plant"] == "arm"``), world frame z up, m:

  - ``world/robot/<body>``: Transform3D per step for bodies that move (translation m,
    quaternion xyzw, from ``qpos_i`` by forward kinematics); static for welded bodies.
  - ``world/robot/<body>/<geom>``: static Transform3D (geom pose in its body) + Mesh3D
    (mesh geoms) or a primitive (Boxes3D / Ellipsoids3D / Cylinders3D / Capsules3D).
  - ``world/floor``: the floor plane as a thin static box.
  - ``world/tracker`` (+ ``/<geom>``): the laser tracker body, static, at
    ``summary["arm"]["tracker_position_m"]``.
  - ``world/tool/{true,estimate,measured}``: Points3D per step, absolute position
    setpoint + deviation/1000 (m); ``.../trail``: LineStrips3D per step, the last
    ``trail_steps`` positions (bounded, so the file grows linearly in the steps).
    ``measured`` starts at k = 1 (no reading at k = 0).
  - ``world/tool/tracker_beam``: LineStrips3D per step, tracker -> measured point.
  - ``world/tool/feasible_set``: Ellipsoids3D per step, centre the estimate (m), half-axes
    ``scale * sqrt(3) * sqrt(P_0_0)/1000`` per axis (m): the minimal axis-aligned ellipsoid
    around the box of the three per-axis position intervals, magnified by ``scale``
    (``feasible_set_scale``; default chosen on the 1-2-5 ladder so that the median set is
    about 2 cm across, see :func:`auto_feasible_set_scale`). The scale is also logged as static
    Scalars at ``world/tool/feasible_set_scale`` and stated in ``info``.

* Every run, per axis ``<axis>`` ("x" for a linear system, X/Y/Z on the arm):

  - ``axes/<axis>/phase``: static Transform3D ``scale = (1, -s, 1)``: velocity up and the
    velocity axis shrunk by ``s`` (a power of ten) for display only, the data below stay
    in state units (mm, mm/s on the arm); ``s`` is in ``info``.
  - ``axes/<axis>/phase/feasible_set``: LineStrips2D per step, the ellipse E(xhat, P)
    projected on [x_0, x_1] (``ellipse_points`` points, closed).
  - ``axes/<axis>/phase/true`` and ``/estimate``: Points2D per step, x[:2] and xhat[:2].
  - ``signals/<axis>/u``, ``/lambda``, ``/cost_bound``: Scalars per step (finite rows).
  - ``signals/<axis>/error_<c>`` with ``error_<c>_bound_plus`` / ``_minus``: x_i - xhat_i
    and +-sqrt(P_i_i) for each state component c (``position``, ``velocity`` for n = 2,
    else ``x<i>``).
  - Arm: ``signals/<axis>/tracker_error`` (y - x_0, mm) with ``tracker_error_bound_plus``
    / ``_minus`` (+-``tracker_r_mm``), from k = 1. Linear: ``signals/<axis>/
    measurement_error`` (y - C x) with +-sqrt(V_0_0) when p = 1.

The default blueprint opens on the 3-D view (arm), the phase planes and the time series.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from robq_sim.errors import InputError, ViewerError

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_TRAIL_STEPS",
    "RECORDING_FILE",
    "auto_feasible_set_scale",
    "build_blueprint",
    "record_run",
    "view_run",
]

Array = NDArray[np.float64]

APPLICATION_ID = "robq-sim"
#: File name :func:`view_run` writes into the run directory.
RECORDING_FILE = "recording.rrd"
#: Length of the per-step tool trails (steps); 100 steps = 1 s at the arm's 10 ms period.
DEFAULT_TRAIL_STEPS = 100
_MM = 1e-3  # m per mm
_TARGET_SET_M = 0.02  # auto feasible-set scale: median magnified set ~2 cm across
_AXIS_COLORS = {"X": (230, 80, 70), "Y": (70, 170, 80), "Z": (60, 110, 220), "x": (60, 110, 220)}
_GREY = (150, 150, 150)
_REQUIRED = ("axis", "k", "t", "x_0", "xhat_0", "P_0_0", "u_0", "lambda", "cost_bound")
_ARM_REQUIRED = ("qpos_0", "tracker_r_mm")


# --------------------------------------------------------------------------- table parsing


@dataclass
class _Axis:
    """One axis' rows, sorted by k: k (N,), t (N,) s, x/xhat (N, n), P (N, n, n), y (N, p),
    V (N, p, p), u (N, m), lam/bound (N,), extra columns by name (N,)."""

    name: str
    k: NDArray[np.int64]
    t: Array
    x: Array
    xhat: Array
    P: Array
    y: Array
    V: Array
    u: Array
    lam: Array
    bound: Array
    C: Array | None

    @property
    def n(self) -> int:
        return self.x.shape[1]


def _family(cols: Sequence[str], prefix: str) -> list[str]:
    """Columns ``prefix_<i>`` in index order."""
    out = [c for c in cols if c.startswith(prefix + "_") and c[len(prefix) + 1:].isdigit()]
    return sorted(out, key=lambda c: int(c[len(prefix) + 1:]))


def _col(table: pa.Table, name: str, sel: NDArray[np.bool_] | None = None) -> Array:
    a = np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=float)
    return a if sel is None else a[sel]


def _matrix(table: pa.Table, prefix: str, rows: int, cols: int, sel: NDArray[np.bool_]) -> Array:
    n_sel = int(np.count_nonzero(sel))
    out = np.full((n_sel, rows, cols), np.nan)
    names = set(table.column_names)
    for i in range(rows):
        for j in range(cols):
            c = f"{prefix}_{i}_{j}"
            if c in names:
                out[:, i, j] = _col(table, c, sel)
    return out


def _parse_axes(table: pa.Table, summary: dict[str, Any]) -> list[_Axis]:
    cols = table.column_names
    missing = [c for c in _REQUIRED if c not in cols]
    if missing:
        raise InputError(f"trajectory table: expected columns {list(_REQUIRED)}, "
                         f"missing {missing} (found {len(cols)} columns)")
    if table.num_rows == 0:
        raise InputError("trajectory table: expected at least one row, found none")
    names = table.column("axis").to_pylist()
    order = list(dict.fromkeys(names))
    axis_arr = np.asarray(names, dtype=object)
    xs, ys, us = _family(cols, "x"), _family(cols, "y"), _family(cols, "u")
    xh = _family(cols, "xhat")
    if len(xh) != len(xs):
        raise InputError(f"trajectory table: expected as many xhat_i as x_i columns, "
                         f"found {len(xh)} and {len(xs)}")
    n, p = len(xs), len(ys)
    axes_info = summary.get("axes", {}) if isinstance(summary, dict) else {}
    out = []
    for name in order:
        sel = axis_arr == name
        k = np.asarray(table.column("k").to_numpy(), dtype=np.int64)[sel]
        idx = np.argsort(k, kind="stable")

        def stack(fam: list[str], sel: NDArray[np.bool_] = sel, idx: NDArray[Any] = idx) -> Array:
            if not fam:
                return np.zeros((len(idx), 0))
            return np.stack([_col(table, c, sel) for c in fam], axis=1)[idx]

        C = axes_info.get(name, {}).get("C")
        out.append(_Axis(
            name=str(name), k=k[idx], t=_col(table, "t", sel)[idx], x=stack(xs), xhat=stack(xh),
            P=_matrix(table, "P", n, n, sel)[idx], y=stack(ys),
            V=_matrix(table, "V", p, p, sel)[idx], u=stack(us),
            lam=_col(table, "lambda", sel)[idx], bound=_col(table, "cost_bound", sel)[idx],
            C=np.asarray(C, dtype=float) if C is not None else None,
        ))
    return out


# --------------------------------------------------------------------------- helpers


def _times(k: NDArray[np.int64], t: Array) -> list[rr.TimeColumn]:
    return [rr.TimeColumn("step", sequence=np.asarray(k, dtype=np.int64)),
            rr.TimeColumn("sim_time", duration=np.asarray(t, dtype=float))]


def _quat_xyzw(wxyz: Array) -> Array:
    """MuJoCo wxyz (..., 4) -> Rerun xyzw (..., 4)."""
    q = np.asarray(wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def _nice_floor(v: float) -> float:
    """Largest value on the 1-2-5 ladder <= v (v > 0)."""
    e = math.floor(math.log10(v))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**e <= v * (1 + 1e-12):
            return m * 10.0**e
    return 10.0**e


def auto_feasible_set_scale(P00_mm2: Array, target_m: float = _TARGET_SET_M) -> float:
    """Magnification (1-2-5 ladder, >= 1) that makes the median magnified position set
    about ``target_m`` across. ``P00_mm2`` (N, 3): per-step P_0_0 of the X, Y, Z axes (mm^2);
    the prior row k = 0 should be left out by the caller."""
    h = np.sqrt(np.clip(np.asarray(P00_mm2, dtype=float), 0.0, None)) * _MM * math.sqrt(3.0)
    h = h[np.isfinite(h)]
    if h.size == 0 or float(np.median(h)) <= 0.0:
        return 1.0
    full = 2.0 * float(np.median(h))
    return max(1.0, _nice_floor(target_m / full))


def _phase_aspect(ax: _Axis) -> float:
    """Power of ten s with s * (velocity spread) ~ position spread, for display only."""
    if ax.n < 2:
        return 1.0
    rest = slice(1, None) if len(ax.k) > 1 else slice(None)
    r = np.sqrt(np.clip(ax.P[rest, 0, 0], 0, None)) / np.sqrt(np.clip(ax.P[rest, 1, 1], 1e-300, None))
    r = r[np.isfinite(r) & (r > 0)]
    if r.size == 0:
        return 1.0
    return float(10.0 ** round(math.log10(float(np.median(r)))))


def _ellipse(center: Array, P: Array, npts: int) -> Array:
    """Boundary of {z: (z-c)' P^-1 (z-c) <= 1} in 2-D, (npts + 1, 2), closed; NaN rows if
    P is not finite."""
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(center))):
        return np.full((npts + 1, 2), np.nan)
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    L = V * np.sqrt(np.clip(w, 0.0, None))
    th = np.linspace(0.0, 2.0 * math.pi, npts + 1)
    th[-1] = 0.0
    return center[None, :] + (L @ np.stack([np.cos(th), np.sin(th)]))[:, :].T


def _component_names(n: int) -> list[str]:
    return ["position", "velocity"] if n == 2 else [f"x{i}" for i in range(n)]


def _send_scalars(rec: rr.RecordingStream, path: str, k: NDArray[np.int64], t: Array,
                  values: Array, *, name: str, color: Sequence[int], width: float = 1.5) -> None:
    """Scalars per step where ``values`` (N,) is finite, styled once with SeriesLines."""
    ok = np.isfinite(values)
    rec.log(path, rr.SeriesLines(names=[name], colors=[color], widths=[width]), static=True)
    if np.any(ok):
        rec.send_columns(path, indexes=_times(k[ok], t[ok]),
                         columns=rr.Scalars.columns(scalars=values[ok]))


# --------------------------------------------------------------------------- arm geometry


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
    if gt == int(T.mjGEOM_PLANE):
        hx = size[0] if size[0] > 0 else 5.0
        hy = size[1] if size[1] > 0 else 5.0
        return rr.Boxes3D(half_sizes=[[hx, hy, 0.0005]], centers=[[0, 0, -0.0005]],
                          colors=[(90, 100, 115, 255)], fill_mode="solid")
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


def _split_coupled(axes: list[_Axis]) -> list[_Axis]:
    """One coupled arm loop (state [x, vx, y, vy, z, vz], reading (3,), command (3,)) as the
    three per-axis views X, Y, Z; any other list unchanged."""
    if len(axes) != 1 or axes[0].n != 6 or axes[0].y.shape[1] != 3 or axes[0].u.shape[1] != 3:
        return axes
    a = axes[0]
    out = []
    for j, nm in enumerate(("X", "Y", "Z")):
        s = slice(2 * j, 2 * j + 2)
        out.append(_Axis(nm, a.k, a.t, a.x[:, s], a.xhat[:, s], a.P[:, s, s], a.y[:, j:j + 1],
                         a.V[:, j:j + 1, j:j + 1], a.u[:, j:j + 1], a.lam, a.bound,
                         None if a.C is None else a.C[j:j + 1, s]))
    return out


def _log_arm(rec: rr.RecordingStream, table: pa.Table, summary: dict[str, Any],
             axes: list[_Axis], *, scale: float | None, trail_steps: int) -> dict[str, Any]:
    import mujoco

    from robq_sim.plants.arm_model import TRACKER_BODY, scene_path

    cols = table.column_names
    missing = [c for c in _ARM_REQUIRED if c not in cols]
    if missing:
        raise InputError(f"arm trajectory table: expected columns {list(_ARM_REQUIRED)}, "
                         f"missing {missing}")
    arm = summary.get("arm")
    if not isinstance(arm, dict) or "setpoint_m" not in arm:
        raise InputError("arm summary: expected an 'arm' entry with 'setpoint_m', "
                         f"found {sorted(arm) if isinstance(arm, dict) else arm!r}")
    row_axis = axes[0].name if axes else ""  # the rows carrying the per-step columns
    axes = _split_coupled(axes)
    names = [a.name for a in axes]
    if names != ["X", "Y", "Z"]:
        raise InputError(f"arm trajectory table: expected the axes ['X', 'Y', 'Z'] or one coupled "
                         f"loop over them, found {names}")
    setpoint = np.asarray(arm["setpoint_m"], dtype=float).reshape(3)

    model = mujoco.MjModel.from_xml_path(str(scene_path()))
    data = mujoco.MjData(model)
    qcols = _family(cols, "qpos")
    if len(qcols) != model.nq:
        raise InputError(f"arm trajectory table: expected {model.nq} qpos_i columns for the "
                         f"scene's nq, found {len(qcols)}")
    tracker_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TRACKER_BODY)
    tracker_pos = np.asarray(arm.get("tracker_position_m", model.body_pos[tracker_id]),
                             dtype=float).reshape(3)

    # per-step rows: the first axis' rows carry the per-step columns
    first = np.asarray(table.column("axis").to_pylist(), dtype=object) == row_axis
    kk = np.asarray(table.column("k").to_numpy(), dtype=np.int64)[first]
    order = np.argsort(kk, kind="stable")
    k = kk[order]
    t = _col(table, "t", first)[order]
    qpos = np.stack([_col(table, c, first) for c in qcols], axis=1)[order]
    r_mm = _col(table, "tracker_r_mm", first)[order]
    N = len(k)

    def body_name(b: int) -> str:
        return model.body(b).name or f"body_{b}"

    def body_entity(b: int) -> str:
        return "world/tracker" if b == tracker_id else f"world/robot/{body_name(b)}"

    # forward kinematics per step
    xpos = np.empty((N, model.nbody, 3))
    xquat = np.empty((N, model.nbody, 4))
    for i in range(N):
        data.qpos[:] = qpos[i]
        mujoco.mj_kinematics(model, data)
        xpos[i] = data.xpos
        xquat[i] = data.xquat

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    moving = []
    for b in range(1, model.nbody):
        ent = body_entity(b)
        if b == tracker_id:
            rec.log(ent, rr.Transform3D(translation=tracker_pos,
                                        quaternion=_quat_xyzw(xquat[0, b])), static=True)
        elif int(model.body_weldid[b]) == 0:
            rec.log(ent, rr.Transform3D(translation=xpos[0, b],
                                        quaternion=_quat_xyzw(xquat[0, b])), static=True)
        else:
            moving.append(ent)
            rec.send_columns(ent, indexes=_times(k, t), columns=rr.Transform3D.columns(
                translation=xpos[:, b], quaternion=_quat_xyzw(xquat[:, b])))
    for g in range(model.ngeom):
        if int(model.geom_group[g]) >= 3:  # collision geoms: hidden, as in MuJoCo's viewers
            continue
        arch = _geom_archetype(model, g)
        if arch is None:
            continue
        b = int(model.geom_bodyid[g])
        gname = model.geom(g).name or f"geom_{g}"
        ent = "world/floor" if b == 0 else f"{body_entity(b)}/{gname}"
        rec.log(ent, rr.Transform3D(translation=model.geom_pos[g],
                                    quaternion=_quat_xyzw(model.geom_quat[g])), static=True)
        rec.log(ent, arch, static=True)

    # tool: true / estimate / measured (absolute, m)
    def per_axis(field: str, comp: int) -> Array:
        out = np.full((N, 3), np.nan)
        for j, ax in enumerate(axes):
            vals = getattr(ax, field)[:, comp]
            m = np.searchsorted(k, ax.k)
            ok = (m < N) & (k[np.clip(m, 0, N - 1)] == ax.k)
            out[m[ok], j] = vals[ok]
        return out

    dev_true, dev_est, dev_meas = per_axis("x", 0), per_axis("xhat", 0), per_axis("y", 0)
    P00 = np.full((N, 3), np.nan)
    for j, ax in enumerate(axes):
        m = np.searchsorted(k, ax.k)
        ok = (m < N) & (k[np.clip(m, 0, N - 1)] == ax.k)
        P00[m[ok], j] = ax.P[ok, 0, 0]
    pos = {"true": setpoint + dev_true * _MM, "estimate": setpoint + dev_est * _MM,
           "measured": setpoint + dev_meas * _MM}
    colors = {"true": (40, 200, 90), "estimate": (240, 140, 30), "measured": (200, 60, 200)}
    for key, p in pos.items():
        ok = np.all(np.isfinite(p), axis=1)
        ent = f"world/tool/{key}"
        rec.log(ent, rr.Points3D.from_fields(colors=[colors[key]],
                                             radii=[rr.Radius.ui_points(5.0)]), static=True)
        rec.log(f"{ent}/trail", rr.LineStrips3D.from_fields(
            colors=[colors[key]], radii=[rr.Radius.ui_points(1.0)]), static=True)
        if not np.any(ok):
            continue
        kk_ok, t_ok, p_ok = k[ok], t[ok], p[ok]
        rec.send_columns(ent, indexes=_times(kk_ok, t_ok),
                         columns=rr.Points3D.columns(positions=p_ok).partition(np.ones(len(p_ok), int)))
        strips = [p_ok[max(0, i - trail_steps + 1):i + 1] for i in range(len(p_ok))]
        rec.send_columns(f"{ent}/trail", indexes=_times(kk_ok, t_ok),
                         columns=rr.LineStrips3D.columns(strips=strips).partition(
                             np.ones(len(strips), int)))
    okm = np.all(np.isfinite(pos["measured"]), axis=1)
    if np.any(okm):
        beams = [np.stack([tracker_pos, q]) for q in pos["measured"][okm]]
        rec.log("world/tool/tracker_beam", rr.LineStrips3D.from_fields(
            colors=[(250, 60, 60, 120)], radii=[rr.Radius.ui_points(0.7)]), static=True)
        rec.send_columns("world/tool/tracker_beam", indexes=_times(k[okm], t[okm]),
                         columns=rr.LineStrips3D.columns(strips=beams).partition(
                             np.ones(len(beams), int)))

    # feasible set: outer ellipsoid of the box of the per-axis position intervals, magnified
    if scale is None:
        scale = auto_feasible_set_scale(P00[k > 0] if np.any(k > 0) else P00)
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise InputError(f"feasible_set_scale: expected a finite number > 0, found {scale!r}")
    half = scale * math.sqrt(3.0) * np.sqrt(np.clip(P00, 0.0, None)) * _MM
    ok = np.all(np.isfinite(half), axis=1) & np.all(np.isfinite(pos["estimate"]), axis=1)
    rec.log("world/tool/feasible_set", rr.Ellipsoids3D.from_fields(
        colors=[(240, 140, 30, 80)], line_radii=[rr.Radius.ui_points(0.5)],
        fill_mode=rr.components.FillMode.TransparentFillMajorWireframe), static=True)
    rec.send_columns("world/tool/feasible_set", indexes=_times(k[ok], t[ok]),
                     columns=rr.Ellipsoids3D.columns(centers=pos["estimate"][ok],
                                                     half_sizes=half[ok]))
    rec.log("world/tool/feasible_set_scale", rr.Scalars([float(scale)]), static=True)

    # tracker error per axis: y - x_0 with +-r
    for ax in axes:
        m = np.searchsorted(k, ax.k)
        okr = (m < N) & (k[np.clip(m, 0, N - 1)] == ax.k)
        r_ax = np.full(len(ax.k), np.nan)
        r_ax[okr] = r_mm[m[okr]]
        err = ax.y[:, 0] - ax.x[:, 0] if ax.y.shape[1] else np.full(len(ax.k), np.nan)
        base = f"signals/{ax.name}/tracker_error"
        c = _AXIS_COLORS.get(ax.name, (60, 110, 220))
        _send_scalars(rec, base, ax.k, ax.t, err, name=f"{ax.name} tracker error (mm)", color=c)
        has = np.isfinite(err)
        _send_scalars(rec, f"{base}_bound_plus", ax.k, ax.t, np.where(has, r_ax, np.nan),
                      name="+r (mm)", color=_GREY, width=1.0)
        _send_scalars(rec, f"{base}_bound_minus", ax.k, ax.t, np.where(has, -r_ax, np.nan),
                      name="-r (mm)", color=_GREY, width=1.0)
    return {"feasible_set_scale": float(scale), "moving_bodies": moving, "steps": N,
            "tracker_position_m": tracker_pos.tolist(),
            "eye": (tracker_pos, setpoint)}


# --------------------------------------------------------------------------- per-axis data


def _log_axes(rec: rr.RecordingStream, axes: list[_Axis], *, plant: str,
              ellipse_points: int) -> dict[str, float]:
    aspects: dict[str, float] = {}
    for ax in axes:
        c = _AXIS_COLORS.get(ax.name, (60, 110, 220))
        sig = f"signals/{ax.name}"
        # phase plane
        if ax.n >= 2:
            s = _phase_aspect(ax)
            aspects[ax.name] = s
            ph = f"axes/{ax.name}/phase"
            rec.log(ph, rr.Transform3D(scale=[1.0, -s, 1.0]), static=True)
            strips = [_ellipse(ax.xhat[i, :2], ax.P[i, :2, :2], ellipse_points)
                      for i in range(len(ax.k))]
            ok = np.array([np.all(np.isfinite(e)) for e in strips], dtype=bool)
            rec.log(f"{ph}/feasible_set", rr.LineStrips2D.from_fields(
                colors=[(240, 140, 30)], radii=[rr.Radius.ui_points(1.5)]), static=True)
            if np.any(ok):
                good = [e for e, o in zip(strips, ok, strict=True) if o]
                rec.send_columns(f"{ph}/feasible_set", indexes=_times(ax.k[ok], ax.t[ok]),
                                 columns=rr.LineStrips2D.columns(strips=good).partition(
                                     np.ones(len(good), int)))
            for key, arr, col in (("true", ax.x, (40, 200, 90)), ("estimate", ax.xhat, (240, 140, 30))):
                okp = np.all(np.isfinite(arr[:, :2]), axis=1)
                rec.log(f"{ph}/{key}", rr.Points2D.from_fields(
                    colors=[col], radii=[rr.Radius.ui_points(5.0)]), static=True)
                if np.any(okp):
                    rec.send_columns(f"{ph}/{key}", indexes=_times(ax.k[okp], ax.t[okp]),
                                     columns=rr.Points2D.columns(positions=arr[okp, :2]).partition(
                                         np.ones(int(okp.sum()), int)))
        # signals
        m = ax.u.shape[1]
        if m == 1:
            _send_scalars(rec, f"{sig}/u", ax.k, ax.t, ax.u[:, 0], name=f"{ax.name} u", color=c)
        else:
            ok = np.all(np.isfinite(ax.u), axis=1)
            rec.log(f"{sig}/u", rr.SeriesLines(names=[f"{ax.name} u_{i}" for i in range(m)]),
                    static=True)
            if np.any(ok):
                rec.send_columns(f"{sig}/u", indexes=_times(ax.k[ok], ax.t[ok]),
                                 columns=rr.Scalars.columns(scalars=ax.u[ok].ravel()).partition(
                                     np.full(int(ok.sum()), m)))
        _send_scalars(rec, f"{sig}/lambda", ax.k, ax.t, ax.lam, name=f"{ax.name} lambda", color=c)
        _send_scalars(rec, f"{sig}/cost_bound", ax.k, ax.t, ax.bound,
                      name=f"{ax.name} cost bound", color=c)
        for i, cname in enumerate(_component_names(ax.n)):
            err = ax.x[:, i] - ax.xhat[:, i]
            bnd = np.sqrt(np.clip(ax.P[:, i, i], 0.0, None))
            base = f"{sig}/error_{cname}"
            _send_scalars(rec, base, ax.k, ax.t, err, name=f"{ax.name} {cname} error", color=c)
            _send_scalars(rec, f"{base}_bound_plus", ax.k, ax.t, bnd, name="+sqrt(P_ii)",
                          color=_GREY, width=1.0)
            _send_scalars(rec, f"{base}_bound_minus", ax.k, ax.t, -bnd, name="-sqrt(P_ii)",
                          color=_GREY, width=1.0)
        if plant != "arm" and ax.y.shape[1] == 1 and ax.C is not None and ax.C.shape == (1, ax.n):
            err = ax.y[:, 0] - ax.x @ ax.C[0]
            bnd = np.sqrt(np.clip(ax.V[:, 0, 0], 0.0, None))
            bnd = np.where(np.isfinite(err), bnd, np.nan)
            base = f"{sig}/measurement_error"
            _send_scalars(rec, base, ax.k, ax.t, err, name=f"{ax.name} y - Cx", color=c)
            _send_scalars(rec, f"{base}_bound_plus", ax.k, ax.t, bnd, name="+sqrt(V)",
                          color=_GREY, width=1.0)
            _send_scalars(rec, f"{base}_bound_minus", ax.k, ax.t, -bnd, name="-sqrt(V)",
                          color=_GREY, width=1.0)
    return aspects


# --------------------------------------------------------------------------- blueprint


def build_blueprint(axes: Sequence[str], *, plant: str, n: int = 2,
                    eye: tuple[Array, Array] | None = None) -> rrb.Blueprint:
    """Default layout: 3-D view (arm) | phase planes over per-axis time-series tabs."""
    comps = _component_names(n)
    phase = [rrb.Spatial2DView(origin=f"axes/{a}", name=f"{a} phase plane") for a in axes] \
        if n >= 2 else []
    tabs = []
    for a in axes:
        s = f"signals/{a}"
        views = [
            rrb.TimeSeriesView(origin=s, contents=[f"{s}/u"], name=f"{a}: u"),
            rrb.TimeSeriesView(origin=s, contents=[f"{s}/lambda", f"{s}/cost_bound"],
                               name=f"{a}: lambda, cost bound"),
        ]
        for c in comps:
            views.append(rrb.TimeSeriesView(
                origin=s, contents=[f"{s}/error_{c}", f"{s}/error_{c}_bound_plus",
                                    f"{s}/error_{c}_bound_minus"], name=f"{a}: {c} error"))
        me = "tracker_error" if plant == "arm" else "measurement_error"
        views.append(rrb.TimeSeriesView(
            origin=s, contents=[f"{s}/{me}", f"{s}/{me}_bound_plus", f"{s}/{me}_bound_minus"],
            name=f"{a}: {me.replace('_', ' ')}"))
        tabs.append(rrb.Grid(*views, name=f"{a} signals"))
    right_parts: list[Any] = []
    if phase:
        right_parts.append(rrb.Horizontal(*phase))
    right_parts.append(rrb.Tabs(*tabs) if len(tabs) > 1 else tabs[0])
    right = rrb.Vertical(*right_parts, row_shares=[1, 2] if phase else None)
    info = rrb.TextDocumentView(origin="info", name="About")
    if plant == "arm":
        eye_ctl = None
        if eye is not None:
            target = np.asarray(eye[1], dtype=float)
            eye_ctl = rrb.EyeControls3D(position=target + np.array([1.1, -1.3, 0.7]),
                                        look_target=target - np.array([0.2, 0.0, 0.15]),
                                        eye_up=[0.0, 0.0, 1.0])
        view3d = rrb.Spatial3DView(origin="world", name="UR5 arm", eye_controls=eye_ctl)
        left = rrb.Tabs(view3d, info)
        layout = rrb.Horizontal(left, right, column_shares=[1, 1])
    else:
        layout = rrb.Horizontal(right, info, column_shares=[4, 1])
    return rrb.Blueprint(layout, collapse_panels=False)


# --------------------------------------------------------------------------- public API


def _info_text(summary: dict[str, Any], extra: dict[str, Any], aspects: dict[str, float]) -> str:
    lines = [f"# robq-sim run: {summary.get('scenario', '?')}", "",
             f"plant: {summary.get('plant', '?')}, seed {summary.get('seed', '?')}, "
             f"controller {summary.get('controller', '?')}, backend {summary.get('backend', '?')}, "
             f"dt {summary.get('dt', '?')} s, status {summary.get('status', '?')}", ""]
    if "feasible_set_scale" in extra:
        lines += [f"**world/tool/feasible_set is magnified {extra['feasible_set_scale']:g}x** "
                  "about the estimate: the outer ellipsoid (half-axes sqrt(3) sqrt(P_0_0)) of the "
                  "box of the X/Y/Z position intervals; the true sets are micrometres wide.", ""]
    if aspects:
        lines += ["Phase planes (axes/<axis>/phase): horizontal x_0, vertical x_1 (up); for "
                  "display the vertical axis is shrunk by s (a Transform3D scale on "
                  "axes/<axis>/phase; the logged points are in state units): "
                  + ", ".join(f"{a}: s = {s:g}" for a, s in aspects.items()), ""]
    lines += ["Timelines: `step` (k) and `sim_time` (t, s)."]
    return "\n".join(lines)


def record_run(
    table: pa.Table,
    summary: dict[str, Any],
    *,
    path: Path | None = None,
    spawn: bool = False,
    connect: str | None = None,
    feasible_set_scale: float | None = None,
    trail_steps: int = DEFAULT_TRAIL_STEPS,
    ellipse_points: int = 64,
) -> Path | None:
    """Build the Rerun recording of a finished run from its table and summary.

    Sinks: ``path`` (an .rrd file, headless), ``spawn=True`` (start a viewer), ``connect``
    (a viewer's gRPC address, ``rerun+http://HOST:PORT/proxy`` or ``HOST:PORT``); any
    combination, at least one. ``feasible_set_scale``: magnification of the arm's 3-D
    feasible set (None: automatic, see :func:`auto_feasible_set_scale`). ``trail_steps``: length
    of the tool trails (steps). Returns ``path`` (or None without a file)."""
    if not isinstance(table, pa.Table):
        raise InputError(f"table: expected a pyarrow.Table, found {type(table).__name__}")
    if not isinstance(summary, dict):
        raise InputError(f"summary: expected a dict, found {type(summary).__name__}")
    if path is None and not spawn and connect is None:
        raise InputError("record_run: expected a sink (path=..., spawn=True or connect=ADDR), "
                         "found none")
    if not isinstance(trail_steps, int) or trail_steps < 1:
        raise InputError(f"trail_steps: expected a whole number >= 1, found {trail_steps!r}")
    if not isinstance(ellipse_points, int) or ellipse_points < 8:
        raise InputError(f"ellipse_points: expected a whole number >= 8, found {ellipse_points!r}")
    plant = summary.get("plant", "linear")
    axes = _parse_axes(table, summary)
    if path is not None and (spawn or connect is not None):
        # the file first, on its own stream: an unreachable viewer must not cost it
        record_run(table, summary, path=path, feasible_set_scale=feasible_set_scale,
                   trail_steps=trail_steps, ellipse_points=ellipse_points)
        record_run(table, summary, spawn=spawn, connect=connect,
                   feasible_set_scale=feasible_set_scale, trail_steps=trail_steps,
                   ellipse_points=ellipse_points)
        return Path(path)

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=None)
    sinks: list[Any] = []
    out = Path(path) if path is not None else None
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(out)))
    if spawn:
        port = 9876
        try:
            rec.spawn(port=port, connect=False)
        except (RuntimeError, OSError) as exc:
            raise ViewerError(f"--rerun-spawn: could not start a Rerun viewer ({exc}); "
                              f"expected the `rerun` viewer and a display") from exc
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
    if connect is not None:
        url = connect if "://" in connect else f"rerun+http://{connect}/proxy"
        if all(getattr(s, "url", None) != url for s in sinks):
            sinks.append(rr.GrpcSink(url))
    rec.set_sinks(*sinks)
    try:
        extra: dict[str, Any] = {}
        if plant == "arm":
            extra = _log_arm(rec, table, summary, axes, scale=feasible_set_scale,
                             trail_steps=trail_steps)
        aspects = _log_axes(rec, axes, plant=plant, ellipse_points=ellipse_points)
        rec.log("info", rr.TextDocument(_info_text(summary, extra, aspects),
                                        media_type="text/markdown"), static=True)
        bp = build_blueprint([a.name for a in axes], plant=plant, n=axes[0].n,
                             eye=extra.get("eye"))
        rec.send_blueprint(bp, make_active=True, make_default=True)
        try:
            rec.flush()
        except RuntimeError as exc:
            where = connect if connect is not None else "the spawned viewer"
            raise ViewerError(f"Rerun viewer at {where}: expected a viewer listening, found none "
                              f"({exc})") from exc
    finally:
        rec.disconnect()
    return out


def view_run(run_dir: Path, path: Path | None = None) -> Path:
    """Record the run in ``run_dir`` (``trajectory.parquet`` + ``summary.json``) to ``path``
    (default ``run_dir/recording.rrd``); returns the file written."""
    run_dir = Path(run_dir)
    traj, summ = run_dir / "trajectory.parquet", run_dir / "summary.json"
    for f in (traj, summ):
        if not f.is_file():
            found = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else "no directory"
            raise InputError(f"run directory {run_dir}: expected {f.name}, found {found}")
    table = pq.read_table(traj)
    summary = json.loads(summ.read_text())
    out = Path(path) if path is not None else run_dir / RECORDING_FILE
    result = record_run(table, summary, path=out)
    assert result is not None
    return result
