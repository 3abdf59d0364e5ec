"""One self-contained HTML report over skin-feature results folders.

``build_report(folders, ...)`` returns the HTML text: the statistics tables
(``skin.tables.build_tables``) and figures rendered with matplotlib's Agg backend and
embedded as base64 PNG (no external files, no scripts):

* detections and matches drawn on the images of one pair (needs the capture: the
  ``capture`` path stored in summary.json, or one given);
* the triangulation-error histogram of the inliers, per detector;
* box plots of the inliers' triangulation errors per capture and detector (and of the
  distances to the ground truth when given);
* the 3-D point cloud of the first capture, inliers blue and outliers red;
* the time per stage (bar chart, mean seconds per frame);
* for a patient-tracking folder (``opticnav track-patient``: patient_motion.csv), the
  motion figure: the displacement of the skin patch's centre (the reference grid's centroid)
  and the rotation vector against frame, estimated and true (the rigid motion of the true
  skin, ``evaluation.motion``), the inliers and the status per frame (and the breathing,
  from the ground truth); with a ground truth also the TRE table.

A folder may hold skin features, a patient motion or both; a report of motion folders only
has no statistics tables. ``write_report(path, html)`` writes it atomically.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from opticnav.capture.reader import open_capture  # noqa: E402
from opticnav.errors import InputError  # noqa: E402
from opticnav.evaluation.motion import (  # noqa: E402
    evaluate_motion_files,
    read_ground_truth,
    truth_motions,
)
from opticnav.evaluation.skin_tables import (  # noqa: E402
    STAT_KEYS,
    ResultsFolder,
    TableOptions,
    build_tables,
    gt_distances,
    load_results,
    read_gt_features,
)
from opticnav.io.atomic import write_json, write_text  # noqa: E402
from opticnav.skin.motion_io import read_motion  # noqa: E402
from opticnav.skin.reference_grid import load_grid  # noqa: E402

__all__ = ["build_report", "write_report", "write_skin_report", "figure_png", "FIGURES",
           "fig_histogram", "fig_boxplots", "fig_timings", "stats_table", "tests_table",
           "timings_table", "img_tag", "CSS"]

FIGURES = ("matches", "histogram", "boxplots", "cloud", "timings", "motion")
MOTION_FILE = "patient_motion.csv"
DET_COLOURS = {"mser": "#1f77b4", "surf": "#ff7f0e"}
INLIER_COLOUR = "#1f4fd8"
OUTLIER_COLOUR = "#d62728"


def _colour(det: str, i: int) -> str:
    return DET_COLOURS.get(det, f"C{i + 2}")


def figure_png(fig, *, dpi: int = 100) -> bytes:
    """PNG bytes of a matplotlib figure (closed afterwards)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


# -- figures ----------------------------------------------------------------------------------

def fig_histogram(folders: Sequence[ResultsFolder]):
    fig, ax = plt.subplots(figsize=(7, 4))
    dets = list(dict.fromkeys(d for f in folders for d in f.features.detector))
    errs = {d: np.concatenate([f.features.triangulation_error_mm[(f.features.detector == d)
                                                                 & f.features.inlier]
                               for f in folders]) for d in dets}
    allv = np.concatenate(list(errs.values())) if errs else np.zeros(0)
    allv = allv[np.isfinite(allv)]
    hi = float(np.percentile(allv, 99)) if allv.size else 1.0
    bins = np.linspace(0, hi if hi > 0 else 1.0, 41)
    for i, d in enumerate(dets):
        v = errs[d][np.isfinite(errs[d])]
        ax.hist(np.clip(v, 0, bins[-1]), bins=bins, alpha=0.55, color=_colour(d, i),
                label=f"{d} (n={v.size}, mean {np.mean(v) if v.size else float('nan'):.3f} mm)")
    ax.set_xlabel("triangulation error of the inliers (mm), last bin: >= 99th percentile")
    ax.set_ylabel("matches")
    ax.set_title("Triangulation error per detector")
    if dets:
        ax.legend()
    ax.grid(alpha=0.3)
    return fig


def fig_boxplots(folders: Sequence[ResultsFolder], distances=None, *, per: str = "capture"):
    n_rows = 2 if distances is not None else 1
    fig, axes = plt.subplots(n_rows, 1, figsize=(max(6, 1.6 * len(folders) + 3), 3.6 * n_rows),
                             squeeze=False)
    dets = list(dict.fromkeys(d for f in folders for d in f.features.detector))
    quantities = [("triangulation error (mm)", None)]
    if distances is not None:
        quantities.append(("distance to ground truth (mm)", distances))
    for ax, (label, dist) in zip(axes[:, 0], quantities):
        data, pos, cols = [], [], []
        for ci, f in enumerate(folders):
            for di, d in enumerate(dets):
                sel = (f.features.detector == d) & f.features.inlier
                v = f.features.triangulation_error_mm[sel] if dist is None else dist[ci][sel]
                v = v[np.isfinite(v)]
                data.append(v if v.size else np.array([np.nan]))
                pos.append(ci * (len(dets) + 1) + di)
                cols.append(_colour(d, di))
        bp = ax.boxplot(data, positions=pos, widths=0.7, showfliers=False, patch_artist=True)
        for patch, c in zip(bp["boxes"], cols):
            patch.set_facecolor(c)
            patch.set_alpha(0.6)
        ax.set_xticks([ci * (len(dets) + 1) + (len(dets) - 1) / 2 for ci in range(len(folders))])
        ax.set_xticklabels([f.name for f in folders], rotation=15)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
        handles = [plt.Rectangle((0, 0), 1, 1, color=_colour(d, i), alpha=0.6)
                   for i, d in enumerate(dets)]
        ax.legend(handles, dets, loc="upper right")
    axes[0, 0].set_title(f"Inliers per {per} and detector (boxes: quartiles, whiskers: "
                         "1.5 IQR)")
    fig.tight_layout()
    return fig


def fig_cloud(folder: ResultsFolder):
    """3-D scatter of the triangulated points: inliers blue, outliers red (points far
    outside the inliers' extent are left out of the view and counted in the legend)."""
    ft = folder.features
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    lo = hi = None
    if len(ft):
        inl = ft.xyz_mm[ft.inlier] if ft.inlier.any() else ft.xyz_mm
        lo, hi = np.percentile(inl, 0.5, axis=0), np.percentile(inl, 99.5, axis=0)
        pad = 0.15 * (hi - lo) + 1.0
        lo, hi = lo - pad, hi + pad
    for sel, c, lab, size in ((~ft.inlier, OUTLIER_COLOUR, "outlier", 6),
                              (ft.inlier, INLIER_COLOUR, "inlier", 3)):
        p = ft.xyz_mm[sel]
        shown = p if lo is None else p[np.all((p >= lo) & (p <= hi), axis=1)]
        hidden = len(p) - len(shown)
        label = f"{lab} ({len(p)}" + (f", {hidden} outside the view)" if hidden else ")")
        ax.scatter(shown[:, 0], shown[:, 1], shown[:, 2], s=size, c=c, label=label,
                   depthshade=False, alpha=0.8)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    if lo is not None:
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(hi[2], lo[2])  # z (depth) grows away from the cameras: camera side up
        ax.set_box_aspect((hi[0] - lo[0], hi[1] - lo[1], max(hi[2] - lo[2], 0.3 * (hi[0] - lo[0]))))
    ax.view_init(elev=25, azim=-60)
    ax.set_title(f"{folder.name}: triangulated skin features (all frames, pairs, detectors)",
                 pad=12)
    ax.legend(loc="upper left")
    return fig


def fig_timings(timings: Sequence[dict], *, title: str = "Time per stage"):
    stages = list(dict.fromkeys(k for t in timings for k in t["stages_s"]))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(stages) + 3), 4))
    w = 0.8 / max(1, len(timings))
    x = np.arange(len(stages))
    for i, t in enumerate(timings):
        v = [t["stages_s"].get(s, np.nan) for s in stages]
        bars = ax.bar(x + (i - (len(timings) - 1) / 2) * w, v, width=w,
                      label=f"{t['capture']} ({t['per_frame_s']:.2f} s/frame)")
        ax.bar_label(bars, fmt="%.2f", fontsize=7)
    ax.set_xticks(x)
    ax.set_xticklabels(stages, rotation=20)
    ax.set_ylabel("mean time per frame (s)")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    return fig


def fig_motion(rows, *, centre_mm, truth=None, breathing=None, title: str = ""):
    """Patient motion against frame: the displacement (mm) of ``centre_mm`` and the rotation
    vector (deg) of the estimate (solid) and of ``truth`` ({frame: Rigid3}, dashed); the
    inliers per frame (blue OK, red LOST) and ``breathing`` ({frame: mm}, grey)."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True)
    frames = np.array([r.frame for r in rows])
    c = np.asarray(centre_mm, np.float64)[None]
    axis_colours = ("#d62728", "#2ca02c", "#1f77b4")

    def curves(poses):
        d = np.full((len(frames), 3), np.nan)
        rv = np.full((len(frames), 3), np.nan)
        for i, p in enumerate(poses):
            if p is not None:
                d[i] = p.apply(c)[0] - c[0]
                rv[i] = np.degrees(p.rvec)
        return d, rv

    est_d, est_r = curves([r.world_k_from_reference for r in rows])
    tru = None if truth is None else curves([truth.get(int(f)) for f in frames])
    for ax, est, k, label in ((axes[0], est_d, 0, "displacement of the patch centre (mm)"),
                              (axes[1], est_r, 1, "rotation vector (deg)")):
        for j, name in enumerate("xyz"):
            ax.plot(frames, est[:, j], "-o", ms=3, color=axis_colours[j], label=f"{name} estimated")
            if tru is not None:
                ax.plot(frames, tru[k][:, j], "--", color=axis_colours[j], alpha=0.7,
                        label=f"{name} true")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(ncol=3 if tru is None else 6, fontsize=7, loc="best")
    ok = np.array([bool(r) for r in rows])
    inl = np.array([max(r.inliers, 0) for r in rows])
    ax = axes[2]
    ax.bar(frames[ok], inl[ok], color="#1f4fd8", label="OK: inliers")
    if (~ok).any():
        ax.bar(frames[~ok], np.maximum(inl[~ok], 0.02 * max(inl.max(), 1)),
               color=OUTLIER_COLOUR, label="LOST (inliers of the rejected pose)")
    ax.set_ylabel("inliers (features)")
    ax.set_xlabel("frame")
    ax.grid(alpha=0.3, axis="y")
    h, lab = ax.get_legend_handles_labels()
    if breathing:
        tw = ax.twinx()
        bf = sorted(breathing)
        tw.plot(bf, [breathing[f] for f in bf], color="#777777", lw=1.2, label="breathing (true)")
        tw.set_ylabel("breathing (mm)")
        h2, l2 = tw.get_legend_handles_labels()
        h, lab = h + h2, lab + l2
    ax.legend(h, lab, fontsize=7, loc="lower right")
    axes[0].set_title(title or "patient motion")
    fig.tight_layout()
    return fig


def fig_matches(folder: ResultsFolder, images: dict, pair: str, frame: int, *,
                max_lines: int = 150, rng_seed: int = 0):
    """The pair's raw images side by side with the frame's features and match lines."""
    a, b = pair.split("|")
    ia, ib = images[a], images[b]
    h = max(ia.shape[0], ib.shape[0])
    canvas = np.zeros((h, ia.shape[1] + ib.shape[1]), np.uint8)
    canvas[:ia.shape[0], :ia.shape[1]] = ia
    canvas[:ib.shape[0], ia.shape[1]:] = ib
    ft = folder.features
    sel = (ft.frame == frame) & (ft.pair == pair)
    fig, ax = plt.subplots(figsize=(12, 12 * h / canvas.shape[1] + 0.6))
    ax.imshow(canvas, cmap="gray", vmin=0, vmax=255, interpolation="antialiased")
    off = ia.shape[1]
    dets = list(dict.fromkeys(ft.detector[sel]))
    rng = np.random.default_rng(rng_seed)
    for i, d in enumerate(dets):
        s = np.flatnonzero(sel & (ft.detector == d))
        c = _colour(d, i)
        ax.scatter(ft.px_a[s, 0], ft.px_a[s, 1], s=10, facecolors="none", edgecolors=c,
                   linewidths=0.8, label=f"{d}: {len(s)} matches")
        ax.scatter(ft.px_b[s, 0] + off, ft.px_b[s, 1], s=10, facecolors="none", edgecolors=c,
                   linewidths=0.8)
        show = rng.permutation(s)[:max_lines // max(1, len(dets))]
        for k in show:
            col = c if ft.inlier[k] else OUTLIER_COLOUR
            ax.plot([ft.px_a[k, 0], ft.px_b[k, 0] + off], [ft.px_a[k, 1], ft.px_b[k, 1]],
                    color=col, lw=0.5, alpha=0.7)
    ax.set_axis_off()
    ax.set_title(f"{folder.name}, frame {frame}, pair {pair} (left {a}, right {b}): matched "
                 f"features; lines: a sample of matches (red: outliers)")
    if dets:
        ax.legend(loc="lower right", fontsize=9)
    return fig


# -- HTML ---------------------------------------------------------------------------------------

CSS = """
body{font-family:system-ui,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222}
h1{font-size:22px}h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:12px;margin:8px 0}
th,td{border:1px solid #ccc;padding:3px 6px;text-align:right}
th{background:#f0f0f0}td.l,th.l{text-align:left}
img{max-width:100%;border:1px solid #ddd;margin:6px 0}
.note{color:#666;font-size:12px}
"""


def _f(v, digits: int = 4) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    try:
        x = float(v)
    except (TypeError, ValueError):
        return html.escape(str(v))
    return "&ndash;" if not math.isfinite(x) else f"{x:.{digits}f}"


def stats_table(rows: Sequence[dict], quantity: str, title: str, *,
                label: str = "capture") -> str:
    """HTML table of ``skin_tables`` rows (``label`` heads the column of their ``capture``
    key: a capture, or a patient in a study)."""
    head = [label, "region", "detector", *STAT_KEYS, "matches", "inliers", "discarded",
            "area cm²", "features/cm²"]
    out = [f"<h3>{html.escape(title)}</h3><table><tr>"]
    out += [f"<th class='l'>{h}</th>" if i < 3 else f"<th>{h}</th>" for i, h in enumerate(head)]
    out.append("</tr>")
    for r in rows:
        s = r.get(quantity)
        if s is None:
            continue
        cells = [f"<td class='l'>{html.escape(str(r[k]))}</td>"
                 for k in ("capture", "region", "detector")]
        cells += [f"<td>{_f(s[k])}</td>" for k in STAT_KEYS]
        cells += [f"<td>{r['n_matches']}</td>", f"<td>{r['n_inliers']}</td>",
                  f"<td>{_f(r['discarded_ratio'], 3)}</td>", f"<td>{_f(r['area_cm2'], 1)}</td>",
                  f"<td>{_f(r['features_per_cm2'], 3)}</td>"]
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "".join(out)


def tests_table(tests: Sequence[dict], *, label: str = "capture") -> str:
    """HTML table of the MSER vs SURF tests of ``skin_tables.build_tables``."""
    if not tests:
        return "<p class='note'>No MSER vs SURF test (needs both detectors).</p>"
    out = [f"<table><tr><th class='l'>{html.escape(label)}</th><th class='l'>quantity</th>"
           "<th>Welch t</th><th>df</th><th>p</th><th>F</th><th>df</th><th>p</th>"
           "<th class='l'>significant (means / variances)</th></tr>"]
    for t in tests:
        if "error" in t:
            out.append(f"<tr><td class='l'>{html.escape(t['capture'])}</td><td class='l'>"
                       f"{html.escape(t['quantity'])}</td><td colspan='7' class='l'>"
                       f"{html.escape(t['error'])}</td></tr>")
            continue
        w, f = t["welch_t"], t["f_test"]
        out.append(f"<tr><td class='l'>{html.escape(t['capture'])}</td><td class='l'>"
                   f"{html.escape(t['quantity'])}</td><td>{_f(w['statistic'], 3)}</td>"
                   f"<td>{_f(w['df'][0], 1)}</td><td>{_f(w['p_value'], 4)}</td>"
                   f"<td>{_f(f['statistic'], 3)}</td><td>{int(f['df'][0])}, {int(f['df'][1])}"
                   f"</td><td>{_f(f['p_value'], 4)}</td><td class='l'>{w['significant']} / "
                   f"{f['significant']}</td></tr>")
    out.append("</table>")
    return "".join(out)


def timings_table(timings: Sequence[dict], *, label: str = "capture") -> str:
    """HTML table of the mean time per frame of each stage (``build_tables``' timings)."""
    stages = list(dict.fromkeys(k for t in timings for k in t["stages_s"]))
    out = [f"<table><tr><th class='l'>{html.escape(label)}</th><th>frames</th>"]
    out += [f"<th>{html.escape(s)}</th>" for s in stages]
    out.append("<th>per frame</th></tr>")
    for t in timings:
        out.append(f"<tr><td class='l'>{html.escape(t['capture'])}</td><td>{t['n_frames']}</td>"
                   + "".join(f"<td>{_f(t['stages_s'].get(s), 3)}</td>" for s in stages)
                   + f"<td>{_f(t['per_frame_s'], 3)}</td></tr>")
    out.append("</table>")
    return "".join(out)


def img_tag(png: bytes, alt: str) -> str:
    """An <img> with the PNG embedded (base64)."""
    return (f"<img alt='{html.escape(alt)}' src='data:image/png;base64,"
            f"{base64.b64encode(png).decode('ascii')}'>")


def build_report(folders: Sequence[ResultsFolder], tables: dict, *, images=None,
                 pair: str | None = None, frame: int | None = None, distances=None,
                 title: str = "opticnav skin-feature report", notes: Sequence[str] = ()) -> str:
    """The report's HTML text. ``images``: {camera: raw grey image} of ``frame`` for the
    detections figure (None: left out, with a note); ``distances``: per folder, the (N,)
    distances to the ground truth (for the box plots)."""
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
             f"</title><style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    parts.append("<p class='note'>Results: " + ", ".join(
        f"{html.escape(f.name)} ({html.escape(str(f.path))})" for f in folders) + "</p>")
    for n in notes:
        parts.append(f"<p class='note'>{html.escape(n)}</p>")
    parts.append("<h2>Statistics</h2>")
    parts.append(stats_table([*tables["rows"], *tables["totals"]], "triangulation_error_mm",
                              "Triangulation error of the inliers (mm)"))
    if tables.get("has_gt"):
        parts.append(stats_table([*tables["rows"], *tables["totals"]], "distance_to_gt_mm",
                                  f"Distance of the inliers to the ground truth (mm, gate "
                                  f"{tables['max_gate_mm']:g} mm)"))
    parts.append(f"<h3>MSER vs SURF (alpha {tables['alpha']:g})</h3>")
    parts.append(tests_table(tables["tests"]))
    parts.append("<h3>Time per stage (mean s per frame)</h3>")
    parts.append(timings_table(tables["timings"]))
    parts.append("<h2>Figures</h2>")
    if images is not None and pair is not None and frame is not None:
        parts.append(img_tag(figure_png(fig_matches(folders[0], images, pair, frame)),
                          "detections and matches"))
    else:
        parts.append("<p class='note'>Detections on the images: the capture was not found "
                     "(pass --capture).</p>")
    parts.append(img_tag(figure_png(fig_histogram(folders)), "triangulation error histogram"))
    parts.append(img_tag(figure_png(fig_boxplots(folders, distances)), "box plots per capture"))
    parts.append(img_tag(figure_png(fig_cloud(folders[0])), "3-D point cloud"))
    if any(t["stages_s"] for t in tables["timings"]):
        parts.append(img_tag(figure_png(fig_timings(tables["timings"])), "time per stage"))
    parts.append("</body></html>\n")
    return "".join(parts)


def write_report(path: str | Path, text: str) -> None:
    """Write the HTML atomically."""
    write_text(path, text)


# -- patient motion ------------------------------------------------------------

def motion_section(folder: Path, *, gt_dir: Path | None = None, name: str | None = None
                   ) -> tuple[str, dict]:
    """(HTML, JSON-able summary) of one patient-tracking folder: a summary line, the TRE
    table against the ground truth (``gt_dir``/patient_motion.csv) and the motion figure."""
    folder = Path(folder)
    name = name or folder.resolve().name
    rows = read_motion(folder / MOTION_FILE)
    if not rows:
        raise InputError("no rows", path=folder / MOTION_FILE)
    grid_file = folder / "reference_grid.npz"
    centre = (load_grid(grid_file).points_mm.mean(axis=0) if grid_file.is_file()
              else np.zeros(3))
    ok = sum(bool(r) for r in rows)
    out = {"name": name, "path": str(folder), "n_frames": len(rows), "n_ok": ok}
    parts = [f"<h2>Patient motion: {html.escape(name)}</h2>",
             f"<p>{ok}/{len(rows)} frames OK; inliers per OK frame: median "
             f"{_f(float(np.median([r.inliers for r in rows if r])) if ok else math.nan, 0)}"
             "</p>"]
    truth = breathing = None
    gt_file = None if gt_dir is None else Path(gt_dir) / MOTION_FILE
    if gt_file is not None and gt_file.is_file():
        res = evaluate_motion_files(folder / MOTION_FILE, gt_file)
        ref = res["reference_frame"]
        out["evaluation"] = res
        g = read_ground_truth(gt_file, reference_frame=ref, estimate=folder / MOTION_FILE)
        truths, _ = truth_motions(g.rows, reference_frame=ref, skin=g.skin)
        truth = truths.get("skin", truths["body"])
        breathing = {r.frame: r.extra["breathing_mm"] for r in g.rows
                     if "breathing_mm" in r.extra}
        parts.append(_tre_table(res))
    parts.append(img_tag(figure_png(fig_motion(
        rows, centre_mm=centre, truth=truth, breathing=breathing,
        title=f"{name}: patient motion (estimated solid, true skin motion dashed)")),
        "patient motion"))
    return "".join(parts), out


def _tre_table(res: dict) -> str:
    out = [f"<p>TRE against the ground truth ({res['n_ok']}/{res['n_frames']} frames tracked; "
           "skin: the rigid motion of the true skin, body: the patient's rigid motion, "
           "which adds the breathing)</p><table><tr><th class='l'>truth</th><th>depth mm</th>"
           "<th>n</th><th>rms mm</th><th>max mm</th><th>rotation rms deg</th>"
           "<th>rotation max deg</th></tr>"]
    for tname, t in res["truths"].items():
        rot = t["rotation_error_deg"]
        for d, v in t["tre_mm"].items():
            out.append(f"<tr><td class='l'>{tname}</td><td>{d}</td><td>{v['n']}</td>"
                       f"<td>{_f(v['rms'])}</td><td>{_f(v['max'])}</td>"
                       f"<td>{_f(rot['rms'], 5)}</td><td>{_f(rot['max'], 5)}</td></tr>")
    out.append("</table>")
    return "".join(out)


# -- the whole report ------------------------------------------------------------

def find_capture(folder, given: str | None) -> Path | None:
    cands = []
    if given:
        p = Path(given)
        if not p.is_dir():
            raise InputError("capture folder not found", path=p, field="--capture")
        return p
    rec = folder.summary.get("capture")
    if isinstance(rec, str) and rec:
        cands += [Path(rec), folder.path / rec]
    for c in cands:
        if (c / "rig.yaml").is_file():
            return c
    return None


def pair_images(capture: Path, folder, pair: str | None, frame: int | None):
    cap = open_capture(capture)
    ft = folder.features
    frames = [f for f in cap.frame_ids if frame is None or f == frame]
    if frame is not None and not frames:
        raise InputError(f"no frame {frame}", path=capture, field="--frame")
    fr = frames[0] if frames else None
    if fr is None:
        return None, None, None
    if pair is None:
        sel = ft.frame == fr
        names, counts = np.unique(ft.pair[sel], return_counts=True)
        if len(names) == 0:
            pairs = cap.rig.pairs() if cap.rig is not None else []
            if not pairs:
                return None, None, None
            pair = "|".join(pairs[0])
        else:
            pair = str(names[int(np.argmax(counts))])
    cams = pair.split("|")
    if len(cams) != 2 or any(c not in cap.cameras for c in cams):
        raise InputError(f"not a pair of the capture's cameras: {pair!r}", field="--pair")
    imgs = {c: cap.read(fr, c) for c in cams}
    if any(v is None for v in imgs.values()):
        return None, None, None
    return imgs, pair, fr


def write_skin_report(results: Sequence[str | Path], *, gt: Sequence[str | Path] | None = None,
                      capture: str | Path | None = None, pair: str | None = None,
                      frame: int | None = None,
                      options: TableOptions | None = None) -> tuple[dict, Path]:
    """report.html and report_tables.json in the first results folder (``opticnav report``);
    returns (the tables, the report's path)."""
    options = options or TableOptions()
    names = [Path(p).resolve().name for p in results]
    # distinct names for the tables, even for folders with the same basename
    names = [n if names.count(n) == 1 else f"{n}#{i + 1}" for i, n in enumerate(names)]
    if gt and len(gt) not in (1, len(results)):
        raise InputError(f"expected 1 or {len(results)} ground-truth folders, got "
                         f"{len(gt)}", field="--gt")
    gt_of = (list(gt) * len(results) if gt and len(gt) == 1 else list(gt)) if gt else \
        [None] * len(results)
    for p in results:
        if not Path(p).is_dir():
            raise InputError("results folder not found", path=p)
    is_motion = [(Path(p) / MOTION_FILE).is_file() for p in results]
    is_skin = [(Path(p) / "features.csv").is_file() or not m
               for p, m in zip(results, is_motion)]
    motion_html, motion = [], []
    for p, n, g, m in zip(results, names, gt_of, is_motion):
        if m:
            h, summary = motion_section(Path(p), gt_dir=None if g is None else Path(g), name=n)
            motion_html.append(h)
            motion.append(summary)
    sel = [i for i, k in enumerate(is_skin) if k]
    out = Path(results[0])
    if not sel:
        tables = {"rows": [], "totals": [], "tests": [], "timings": [], "has_gt": False,
                  "motion": motion}
        text = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>opticnav patient "
                f"motion report</title><style>{CSS}</style></head><body><h1>opticnav "
                f"patient motion report</h1>{''.join(motion_html)}</body></html>\n")
        write_report(out / "report.html", text)
        write_json(out / "report_tables.json", tables)
        return tables, out / "report.html"
    folders = [load_results(results[i], name=names[i]) for i in sel]
    gts = None
    if gt:
        gts = [read_gt_features(gt_of[i]) for i in sel]
    tables = build_tables(folders, gt=gts, options=options)
    dist = None
    if gts is not None:
        dist = [gt_distances(f.features, gg, options.max_gate_mm) for f, gg in zip(folders, gts)]
    cap_dir = find_capture(folders[0], None if capture is None else str(capture))
    imgs = None
    notes = []
    if cap_dir is not None:
        imgs, pair, frame = pair_images(cap_dir, folders[0], pair, frame)
        notes.append(f"Capture of {folders[0].name}: {cap_dir}")
    else:
        pair = frame = None
    text = build_report(folders, tables, images=imgs, pair=pair, frame=frame, distances=dist,
                        notes=notes)
    if motion_html:
        text = text.replace("</body></html>\n", "".join(motion_html) + "</body></html>\n")
        tables["motion"] = motion
    write_report(out / "report.html", text)
    write_json(out / "report_tables.json", tables)
    return tables, out / "report.html"
