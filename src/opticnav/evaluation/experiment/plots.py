"""The sweep's plots: trajectories (square, circle) and error vs distance / marker size (PNG),
one row of panels per image condition."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from opticnav.evaluation.experiment.spec import NO_MASK, ExperimentOptions, fmt_mm
from opticnav.io.atomic import atomic_path


def _plane_basis(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c)
    return c, Vt[:2]


def _savefig(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def _plot_frame_errors(ax, tracked, truth, marker: str, label: str) -> None:
    from opticnav.geometry.rigid import align

    common, it, ig = np.intersect1d(tracked.frames, truth.frames, return_indices=True)
    P, G = tracked.positions_mm[it], truth.positions_mm[ig]
    ax.plot(common, np.linalg.norm(P - G, axis=1), "-" + marker, ms=4, mfc="none",
            label=f"{label}, no alignment")
    al = align(P, G)
    if al:
        ax.plot(common, al.residuals_mm, ":" + marker, ms=4, mfc="none",
                label=f"{label}, after SVD")


def write_plots(out: Path, options: ExperimentOptions, records: Sequence[dict]) -> list[Path]:
    """Trajectory plots (square, circle) and error vs distance / marker size (PNG); each
    figure has one row of panels per image condition (ideal above realistic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from opticnav.evaluation.poses import read_poses
    from opticnav.geometry.rigid import align

    written = []
    rig = "calibrated" if "calibrated" in options.rigs else "true"
    sp = "rgb" if "rgb" in options.colour_spaces else NO_MASK
    ref_s = options.reference_marker_mm
    conds = options.conditions

    def track_and_truth(r):
        tr = read_poses(out / r["poses_csv"]).get(0)
        gt = read_poses(out / "renders" / r["render"] / "gt" / "poses.csv")[0]
        traj = json.loads((out / "renders" / r["render"] / "gt" / "trajectory.json")
                          .read_text(encoding="utf-8"))
        return tr, gt, traj

    def candidates(traj_kind, cond):
        cands = [r for r in records if r["trajectory"] == traj_kind and r["rig"] == rig
                 and r["conditions"] == cond and r["marker_mm"] == ref_s and r["poses_csv"]
                 and r["distance_mm"] == options.reference_distance_mm
                 and r["colour_space"] == (sp if r["phantom"] == "colour" else NO_MASK)]
        cands.sort(key=lambda r: (r["phantom"] != "colour", r["refine"]))
        return [r for r in cands if r["phantom"] == cands[0]["phantom"]] if cands else []

    for traj_kind in ("square", "circle"):
        per_cond = [(c, candidates(traj_kind, c)) for c in conds]
        per_cond = [(c, cands) for c, cands in per_cond if cands]
        if not per_cond:
            continue
        n = len(per_cond)
        if traj_kind == "square":
            fig, axes = plt.subplots(n, 2, figsize=(11, 5.2 * n), squeeze=False,
                                     gridspec_kw={"width_ratios": [1.2, 1]})
        else:
            fig = plt.figure(figsize=(12, 5.5 * n))
        for row, (cond, cands) in enumerate(per_cond):
            phantom = cands[0]["phantom"]
            _, gt, traj = track_and_truth(cands[0])
            if traj_kind == "square":
                ax, ax_err = axes[row]
                dense = np.asarray(traj["waypoints_mm"])
                c, B = _plane_basis(np.asarray(traj["corners_mm"]))
                d2 = (dense - c) @ B.T
                ax.plot(d2[:, 0], d2[:, 1], "k-", lw=1, label="truth (platform path)")
                g2 = (gt.positions_mm - c) @ B.T
                ax.plot(g2[:, 0], g2[:, 1], "k.", ms=4)
                for r, m in zip(cands, ("o", "x", "+", "s")):
                    tr, _, _ = track_and_truth(r)
                    if tr is None:
                        continue
                    p2 = (tr.positions_mm - c) @ B.T
                    ax.plot(p2[:, 0], p2[:, 1], m, ms=5, mfc="none",
                            label=f"tracked, {r['refine']} ({r['rig']} rig, "
                                  f"{r['colour_space']})")
                    _plot_frame_errors(ax_err, tr, gt, m, r["refine"])
                ax.set_aspect("equal")
                ax.set_xlabel("platform plane u (mm)")
                ax.set_ylabel("platform plane v (mm)")
                ax.set_title(f"{cond}: XY platform, {fmt_mm(ref_s)} mm {phantom} marker at "
                             f"{fmt_mm(options.reference_distance_mm)} mm (no alignment)",
                             fontsize=9)
            else:
                phi = np.linspace(0, 2 * np.pi, 200)
                cen, e1, e2 = (np.asarray(traj[k]) for k in ("centre_mm", "e1", "e2"))
                dense = cen + traj["radius_mm"] * (np.cos(phi)[:, None] * e1
                                                   + np.sin(phi)[:, None] * e2)
                ax = fig.add_subplot(n, 2, 2 * row + 1, projection="3d")
                ax_err = fig.add_subplot(n, 2, 2 * row + 2)
                ax.plot(*dense.T, "k-", lw=1, label="truth (circle)")
                for r, m in zip(cands, ("o", "x", "+", "s")):
                    tr, _, _ = track_and_truth(r)
                    if tr is None:
                        continue
                    ax.scatter(*tr.positions_mm.T, marker=m, s=18,
                               label=f"tracked, {r['refine']} ({r['rig']} rig, "
                                     f"{r['colour_space']})")
                    _plot_frame_errors(ax_err, tr, gt, m, r["refine"])
                    common, it, ig = np.intersect1d(tr.frames, gt.frames, return_indices=True)
                    al = align(tr.positions_mm[it], gt.positions_mm[ig])
                    if al:
                        ax.scatter(*al.apply(tr.positions_mm[it]).T, marker=".", s=10,
                                   label=f"tracked, {r['refine']}, after SVD alignment")
                ax.set_xlabel("x (mm)")
                ax.set_ylabel("y (mm)")
                ax.set_zlabel("z (mm)")
                ax.set_title(f"{cond}: robot circle, {fmt_mm(ref_s)} mm {phantom} marker at "
                             f"{fmt_mm(options.reference_distance_mm)} mm", fontsize=9)
            ax.legend(fontsize=7, loc="best")
            ax_err.set_xlabel("frame")
            ax_err.set_ylabel("position error (mm)")
            ax_err.set_title(f"{cond}: per-frame error, no alignment (solid), after SVD "
                             "(dotted)", fontsize=9)
            ax_err.grid(alpha=0.3)
            ax_err.legend(fontsize=7)
        fig.tight_layout()
        path = out / "plots" / f"trajectory_{traj_kind}.png"
        _savefig(fig, path)
        plt.close(fig)
        written.append(path)

    grey = [r for r in records if r["phantom"] == "grey" and r["trajectory"] == "square"]
    if grey:
        for xname, lname in (("distance_mm", "marker_mm"), ("marker_mm", "distance_mm")):
            fig, axes = plt.subplots(len(conds), len(options.rigs),
                                     figsize=(5.5 * len(options.rigs), 4.2 * len(conds)),
                                     squeeze=False, sharey=True)
            for ax_row, cond in zip(axes, conds):
                for ax, rg in zip(ax_row, options.rigs):
                    for li, lv in enumerate(sorted({r[lname] for r in grey})):
                        for ref, ls in zip(options.refinements, ("-", "--")):
                            pts = sorted((r[xname], _nan(r["error_mm"]["mean"])) for r in grey
                                         if r[lname] == lv and r["rig"] == rg
                                         and r["refine"] == ref and r["conditions"] == cond)
                            if not pts:
                                continue
                            x, y = zip(*pts)
                            ax.plot(x, y, ls, marker="o", color=f"C{li}",
                                    label=f"{fmt_mm(lv)} mm {lname.split('_')[0]}, {ref}")
                    ax.set_xlabel(xname.replace("_mm", " (mm)").replace("_", " "))
                    ax.set_ylabel("mean position error, no alignment (mm)")
                    ax.set_title(f"{cond}: {rg} rig (grey card, XY platform)")
                    ax.grid(alpha=0.3)
                    ax.legend(fontsize=7)
            fig.tight_layout()
            path = out / "plots" / f"error_vs_{xname.split('_')[0]}.png"
            _savefig(fig, path)
            plt.close(fig)
            written.append(path)
    return written
