"""`rdv export-mcap DIR`: a run as an MCAP file with the Foxglove schemas, so Foxglove's 3D panel
shows the boat, the platform, the funnel, the vehicles and their plans, and its plot panel the
distances, funnel margins and solve times. Times are the run's simulated time (t = 0 at the
first step), not wall-clock time. The channels are listed in docs/RECORDS.md.
"""

from __future__ import annotations

import json
import math
import sys
from itertools import combinations, pairwise
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from agents.constraints import h_c, scaled_distance
from agents.layout import B_PSI
from sim.analysis.metrics import solve_cpu_ms
from sim.analysis.records import Run, RunDirError, load_run

__all__ = ["METRICS_SCHEMA", "TOPIC_METRICS", "TOPIC_SCENE", "TOPIC_TF", "export_mcap", "main"]

TOPIC_SCENE = "/scene"
TOPIC_TF = "/tf"
TOPIC_METRICS = "/metrics"
WORLD, BOAT, PLATFORM = "world", "boat", "platform"

_RGB = {"tab:orange": (1.0, 0.5, 0.05), "tab:blue": (0.12, 0.47, 0.71),
        "tab:green": (0.17, 0.63, 0.17), "tab:purple": (0.58, 0.4, 0.74),
        "tab:brown": (0.55, 0.34, 0.29), "tab:pink": (0.89, 0.47, 0.76),
        "tab:olive": (0.74, 0.74, 0.13), "tab:cyan": (0.09, 0.75, 0.81),
        "tab:gray": (0.5, 0.5, 0.5)}
_ORDER = tuple(_RGB)  # f1 orange, as in sim/plots.py

#: JSON schema of the /metrics messages (one per control step).
METRICS_SCHEMA: dict[str, Any] = {
    "title": "rdv.StepMetrics",
    "type": "object",
    "properties": {
        "step": {"type": "integer"},
        "t": {"type": "number", "description": "simulated time at the start of the step, s"},
        "min_pair_distance_m": {"type": ["number", "null"],
                                "description": "min over pairs and the step's substeps"},
        "pair_distance_m": {"type": "object", "additionalProperties": {"type": "number"},
                            "description": "per pair 'fi-fj': min ||C(p_i - p_j)|| in the step"},
        "hc_margin_m": {"type": "object", "additionalProperties": {"type": "number"},
                        "description": "per follower: min h_C over the step's substeps"},
        "solve_ms": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
        "solve_cpu_ms": {"type": "object", "additionalProperties": {"type": ["number", "null"]},
                         "description": "the same solves' CPU time (no waits for a core)"},
        "iterations": {"type": "object", "additionalProperties": {"type": "integer"}},
        "lam_P": {"type": "object", "additionalProperties": {"type": ["number", "null"]},
                  "description": "lambda_max of the leader prediction covariance, m^2"},
        "mode": {"type": "object", "additionalProperties": {"type": "string"}},
        "landed": {"type": "integer", "description": "followers landed after this step"},
        "R": {"type": "number"},
        "theorem2_bound": {"type": "number"},
    },
}


def _ts(t: float) -> Timestamp:
    ns = round(t * 1e9)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _ns(t: float) -> int:
    return round(t * 1e9)


def _color(i: int, a: float = 1.0) -> Color:
    r, g, b = _RGB[_ORDER[i % len(_ORDER)]]
    return Color(r=r, g=g, b=b, a=a)


def _quat_zyx(phi: float, theta: float, psi: float) -> Quaternion:
    """Quaternion of the ZYX (yaw psi, pitch theta, roll phi) rotation, as in agents/models."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return Quaternion(x=sr * cp * cy - cr * sp * sy, y=cr * sp * cy + sr * cp * sy,
                      z=cr * cp * sy - sr * sp * cy, w=cr * cp * cy + sr * sp * sy)


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0))


def _num(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _interp(fine_t: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-step values (S+1, ...) linearly interpolated to the fine samples (K, ...)."""
    flat = values.reshape(values.shape[0], -1)
    cols = [np.interp(fine_t, t, np.nan_to_num(flat[:, c])) for c in range(flat.shape[1])]
    return np.stack(cols, -1).reshape((len(fine_t), *values.shape[1:]))


def _funnel_lines(r: float, h_s: float, beta: float) -> LinePrimitive:
    """The surface h_C = 0 as a wire frame (rings and meridians) in the platform frame."""
    rho = np.linspace(0.0, r + 1.5, 16)
    z = h_s / (1.0 + np.exp(-beta * (rho**2 - r**2)))
    ang = np.linspace(0.0, 2 * np.pi, 33)
    pts: list[Point3] = []
    for rr, zz in zip(rho[1:], z[1:], strict=True):  # rings: consecutive point pairs
        ring = [(rr * math.cos(a), rr * math.sin(a), zz) for a in ang]
        for p, q in pairwise(ring):
            pts += [Point3(x=p[0], y=p[1], z=p[2]), Point3(x=q[0], y=q[1], z=q[2])]
    for a in ang[:-1:2]:  # meridians
        prof = [(rr * math.cos(a), rr * math.sin(a), zz) for rr, zz in zip(rho, z, strict=True)]
        for p, q in pairwise(prof):
            pts += [Point3(x=p[0], y=p[1], z=p[2]), Point3(x=q[0], y=q[1], z=q[2])]
    return LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(), thickness=0.02,
                         points=pts, color=Color(r=0.35, g=0.35, b=0.35, a=0.5))


def _static_entities(run: Run, ts: Timestamp) -> list[SceneEntity]:
    """Boat, platform with its landing spots, and funnel: frame-locked, so they ride their
    frames (the boat frame turns with the heading; the spots c_i are world-aligned offsets
    from the platform centre, so the platform frame only translates)."""
    rec = run.record
    r = float(rec["r_platform"])
    h_s, beta, r_safe = float(rec["h_s"]), float(rec["beta"]), float(rec["r_safe"])
    spots = np.asarray(rec["spots"], float)
    hull = SceneEntity(timestamp=ts, frame_id=BOAT, id="boat", frame_locked=True, cubes=[
        CubePrimitive(pose=_pose(z=-0.3), size=Vector3(x=2.8 * r, y=1.5 * r, z=0.5),
                      color=Color(r=0.75, g=0.75, b=0.78, a=1.0))])
    deck = SceneEntity(
        timestamp=ts, frame_id=PLATFORM, id="platform", frame_locked=True,
        cylinders=[CylinderPrimitive(pose=_pose(z=-0.01), size=Vector3(x=2 * r, y=2 * r, z=0.02),
                                     bottom_scale=1.0, top_scale=1.0,
                                     color=Color(r=0.84, g=0.15, b=0.16, a=0.5))]
        + [CylinderPrimitive(pose=_pose(x=c[0], y=c[1], z=0.0),
                             size=Vector3(x=2 * r_safe, y=2 * r_safe, z=0.01),
                             bottom_scale=1.0, top_scale=1.0, color=_color(i, 0.6))
           for i, c in enumerate(spots)],
        texts=[TextPrimitive(pose=_pose(x=c[0], y=c[1], z=0.05), billboard=True, font_size=12.0,
                             scale_invariant=True, color=_color(i), text=f"spot {n}")
               for i, (c, n) in enumerate(zip(spots, run.names, strict=True))])
    funnel = SceneEntity(timestamp=ts, frame_id=PLATFORM, id="funnel", frame_locked=True,
                         lines=[_funnel_lines(r, h_s, beta)])
    return [hull, deck, funnel]


def _line(points: np.ndarray, color: Color, thickness: float = 0.04) -> LinePrimitive:
    pts = points[np.all(np.isfinite(points), axis=1)]
    return LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(), thickness=thickness,
                         points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                                 for p in pts], color=color)


def _scene(run: Run, step: int, static: list[SceneEntity]) -> SceneUpdate:
    """The scene at control step `step`: vehicles, their plans and their paths so far."""
    rec = run.record
    t = float(rec["t"][step])
    ts = _ts(t)
    sub = int(rec["substeps"])
    R, c_z = float(rec["R"]), float(rec.get("c_z", 1.0))
    plans = np.asarray(rec["plans"], float)
    fine_p = np.asarray(rec["fine_p"], float)
    landed = np.asarray(rec["landed"], bool)[step]
    ents = list(static)
    for i, n in enumerate(run.names):
        col = _color(i)
        mode = str(rec["modes"][min(step, len(rec["modes"]) - 1), i])
        state = "landed" if landed[i] else (mode or "no record")  # "": no decision recorded
        ents.append(SceneEntity(
            timestamp=ts, frame_id=n, id=f"vehicle/{n}", frame_locked=True,
            cubes=[CubePrimitive(pose=_pose(), size=Vector3(x=0.45, y=0.45, z=0.12), color=col)],
            # the safety ellipsoid: two followers keep ||C (p_i - p_j)|| >= R when theirs
            # (semi-axes R/2, R/2, R/(2 c_z)) do not overlap
            spheres=[SpherePrimitive(pose=_pose(), size=Vector3(x=R, y=R, z=R / c_z),
                                     color=_color(i, 0.15))],
            texts=[TextPrimitive(pose=_pose(z=0.5), billboard=True, font_size=14.0,
                                 scale_invariant=True, color=col, text=f"{n} {state}")]))
        lines = [_line(fine_p[: step * sub + 1, i], _color(i, 0.9), 0.03)]
        ents.append(SceneEntity(timestamp=ts, frame_id=WORLD, id=f"path/{n}", lines=lines))
        plan = plans[step, i, :, :3] if step < plans.shape[0] else np.full((0, 3), np.nan)
        ents.append(SceneEntity(timestamp=ts, frame_id=WORLD, id=f"plan/{n}",
                                lines=[_line(plan, _color(i, 0.8), 0.05)] if len(plan) else []))
    return SceneUpdate(entities=ents)


def _transforms(run: Run) -> list[tuple[float, FrameTransforms]]:
    """world -> boat, platform and each vehicle at every plant substep."""
    rec = run.record
    fine_t, t = np.asarray(rec["fine_t"], float), np.asarray(rec["t"], float)
    fine_p, fine_pl = np.asarray(rec["fine_p"], float), np.asarray(rec["fine_pl"], float)
    psi_boat = _interp(fine_t, t, np.unwrap(np.asarray(rec["xl"], float)[:, B_PSI]))
    att = _interp(fine_t, t, np.asarray(rec["x"], float)[:, :, 6:9])  # (K, M, 3) phi theta psi
    out = []
    for k, tk in enumerate(fine_t):
        ts = _ts(float(tk))
        c = fine_pl[k]
        tfs = [FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=BOAT,
                              translation=Vector3(x=c[0], y=c[1], z=c[2]),
                              rotation=_quat_zyx(0.0, 0.0, float(psi_boat[k]))),
               FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=PLATFORM,
                              translation=Vector3(x=c[0], y=c[1], z=c[2]),
                              rotation=Quaternion(w=1.0))]
        for i, n in enumerate(run.names):
            p = fine_p[k, i]
            tfs.append(FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=n,
                                      translation=Vector3(x=p[0], y=p[1], z=p[2]),
                                      rotation=_quat_zyx(*(float(a) for a in att[k, i]))))
        out.append((float(tk), FrameTransforms(transforms=tfs)))
    return out


def _step_metrics(run: Run) -> list[dict[str, Any]]:
    """One /metrics message per control step, the minima taken over the step's substeps."""
    rec = run.record
    names, S, sub = run.names, run.steps, int(rec["substeps"])
    fp, pl = np.asarray(rec["fine_p"], float), np.asarray(rec["fine_pl"], float)
    c_z = float(rec.get("c_z", 1.0))
    pairs = list(combinations(range(len(names)), 2))
    d = (np.stack([scaled_distance(fp[:, i], fp[:, j], c_z) for i, j in pairs], -1)
         if pairs else np.zeros((fp.shape[0], 0)))
    hc = h_c(fp, pl[:, None, :2], float(rec["h_s"]), float(rec["beta"]),
             float(rec["r_platform"]))
    landed = np.asarray(rec["landed"], bool)
    msgs = []
    cpu = solve_cpu_ms(rec)
    for s in range(S):
        win = slice(s * sub, (s + 1) * sub + 1)
        dmin = d[win].min(axis=0) if pairs else np.zeros(0)
        msgs.append({
            "step": s, "t": float(rec["t"][s]),
            "min_pair_distance_m": _num(dmin.min()) if dmin.size else None,
            "pair_distance_m": {f"{names[i]}-{names[j]}": float(v)
                                for (i, j), v in zip(pairs, dmin, strict=True)},
            "hc_margin_m": {n: float(v) for n, v in zip(names, hc[win].min(axis=0),
                                                         strict=True)},
            "solve_ms": {n: _num(v) for n, v in zip(names, rec["solve_ms"][s], strict=True)},
            "solve_cpu_ms": {n: _num(v) for n, v in zip(names, cpu[s], strict=True)},
            "iterations": {n: int(v) for n, v in zip(names, rec["iterations"][s], strict=True)},
            "lam_P": {n: _num(v) for n, v in zip(names, rec["lam_P"][s], strict=True)},
            "mode": {n: str(v) for n, v in zip(names, rec["modes"][s], strict=True)},
            "landed": int(landed[min(s + 1, len(landed) - 1)].sum()),
            "R": float(rec["R"]), "theorem2_bound": float(rec["theorem2_bound"]),
        })
    return msgs


def export_mcap(run_dir: str | Path, path: str | Path | None = None) -> Path:
    """Write the run in `run_dir` to the MCAP file `path` (default: <run_dir>/run.mcap).

    /scene: one SceneUpdate per recorded state (S + 1), /tf: one FrameTransforms per plant
    substep (S * substeps + 1), /metrics: one JSON message per control step (S).
    """
    run = load_run(run_dir)
    dest = Path(path) if path is not None else run.path / "run.mcap"
    dest.parent.mkdir(parents=True, exist_ok=True)
    t = np.asarray(run.record["t"], float)
    ctx = foxglove.Context()  # a private context: nothing reaches the global one's sinks
    schema = foxglove.Schema(name="rdv.StepMetrics", encoding="jsonschema",
                             data=json.dumps(METRICS_SCHEMA).encode())
    with foxglove.open_mcap(dest, allow_overwrite=True, context=ctx) as writer:
        scene = SceneUpdateChannel(TOPIC_SCENE, context=ctx)
        tf = FrameTransformsChannel(TOPIC_TF, context=ctx)
        metrics = foxglove.Channel(TOPIC_METRICS, schema=schema, message_encoding="json",
                                   context=ctx)
        static = _static_entities(run, _ts(0.0))
        for tk, msg in _transforms(run):
            tf.log(msg, log_time=_ns(tk))
        for s in range(len(t)):
            scene.log(_scene(run, s, static), log_time=_ns(float(t[s])))
        for m in _step_metrics(run):
            metrics.log(json.dumps(m).encode(), log_time=_ns(m["t"]))
        writer.write_metadata("run", {
            "scenario": str(run.metrics.get("scenario", "")), "seed": str(run.metrics.get("seed")),
            "config_digest": run.digest, "steps": str(run.steps),
            "followers": ",".join(run.names)})
        for name in ("config.json", "metrics.json"):
            writer.attach(log_time=0, create_time=0, name=name, media_type="application/json",
                          data=(run.path / name).read_bytes())
    return dest


def main(args) -> int:
    """`rdv export-mcap DIR [--out FILE]`."""
    try:
        dest = export_mcap(args.dir, getattr(args, "out", None))
    except RunDirError as exc:
        print(f"rdv: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {dest}")
    return 0
