"""Plotly figures (as plain JSON dicts) of a dataset's manifest and views: the paper's pictures."""

from __future__ import annotations

import numpy as np

from schemas.manifest import DatasetViews, GridEntropy, Manifest

MAX_CURVE_DEMOS = 60  # distance curves drawn per dataset (views.json keeps up to 500)


def _layout(title: str, **kw) -> dict:
    # The title sits below the row of Plotly's toolbar (top right, about 30 px high), so a long
    # title never runs under it; the width comes from the page (the plots are responsive).
    return {
        "title": {
            "text": title,
            "font": {"size": 14},
            "x": 0.01,
            "xanchor": "left",
            "yref": "container",
            "y": 1,
            "yanchor": "top",
            "pad": {"t": 34},
        },
        "margin": {"l": 55, "r": 20, "t": 72, "b": 45},
        "height": 420,
        "autosize": True,
        **kw,
    }


def top_view_axes(x_lo: float, x_hi: float, y_lo: float, y_hi: float) -> tuple[dict, dict, bool]:
    """Axes of a top view framed on the box [x_lo, x_hi] x [y_lo, y_hi], one metre the same on
    both axes. A box deeper (x) than wide (y) is drawn as the rendered videos show the scene,
    from behind: x up the page, y to the left, so that it is wider than tall and fills a wide
    column (x to the right would make it a narrow one). Returns (xaxis, yaxis, transposed):
    transposed, a trace's screen x is the world y."""
    transposed = (y_hi - y_lo) > (x_hi - x_lo)
    if transposed:
        horizontal = {"title": {"text": "y (m), to the left"}, "range": [y_hi, y_lo], "constrain": "domain"}
        vertical = {"title": {"text": "x (m)"}, "range": [x_lo, x_hi], "scaleanchor": "x", "constrain": "domain"}
    else:
        horizontal = {"title": {"text": "x (m)"}, "range": [x_lo, x_hi], "constrain": "domain"}
        vertical = {"title": {"text": "y (m)"}, "range": [y_lo, y_hi], "scaleanchor": "x", "constrain": "domain"}
    return horizontal, vertical, transposed


def _cells_with_data(grid: list[list[float | None]]) -> tuple[range, range]:
    """The index ranges of the cells that hold a value, one cell more on every side (all cells
    when none does)."""
    nx, ny = len(grid), len(grid[0]) if grid else 0
    have = [(i, j) for i in range(nx) for j in range(ny) if grid[i][j] is not None]
    if not have:
        return range(nx), range(ny)
    i0, i1 = min(i for i, _ in have), max(i for i, _ in have)
    j0, j1 = min(j for _, j in have), max(j for _, j in have)
    return range(max(i0 - 1, 0), min(i1 + 2, nx)), range(max(j0 - 1, 0), min(j1 + 2, ny))


def entropy_heatmap(report: GridEntropy, title: str) -> dict:
    """Cell entropies over the cells that hold data (white where a cell has too few samples),
    framed as a top view (top_view_axes)."""
    grid = report.grid
    ox, oy = report.origin
    c = report.cell_size
    ii, jj = _cells_with_data(grid)
    xs = [round(ox + (i + 0.5) * c, 4) for i in ii]
    ys = [round(oy + (j + 0.5) * c, 4) for j in jj]
    xaxis, yaxis, transposed = top_view_axes(ox + ii.start * c, ox + ii.stop * c, oy + jj.start * c, oy + jj.stop * c)
    if transposed:  # screen rows are world x, columns world y
        z, hx, hy = [[grid[i][j] for j in jj] for i in ii], ys, xs
    else:  # rows = y, as Plotly draws them
        z, hx, hy = [[grid[i][j] for i in ii] for j in jj], xs, ys
    return {
        "data": [
            {
                "type": "heatmap",
                "z": z,
                "x": hx,
                "y": hy,
                "zmin": 0,
                "zmax": 1,
                "colorscale": "Viridis",
                "colorbar": {"title": {"text": "H"}},
                "hoverongaps": False,
            }
        ],
        "layout": _layout(
            f"{title} (mean {report.mean:.3f})" if report.mean is not None else title,
            xaxis=xaxis,
            yaxis=yaxis,
        ),
    }


def distance_curves(manifest: Manifest, views: DatasetViews) -> dict:
    """Normalised distance to goal against completion per demo, regrasps as dots, regrasp entropy as bars."""
    data = []
    reg = manifest.entropy.regrasp
    n = len(reg.entropy)
    data.append(
        {
            "type": "bar",
            "x": [(i + 0.5) / n for i in range(n)],
            "y": reg.entropy,
            "width": 1.0 / n,
            "marker": {"color": "rgba(128,128,128,0.35)"},
            "name": "regrasp entropy",
            "yaxis": "y2",
            "hovertemplate": "interval %{x:.2f}: H=%{y:.2f}<extra></extra>",
        }
    )
    for d in views.curves[:MAX_CURVE_DEMOS]:
        data.append(
            {
                "type": "scatter",
                "mode": "lines",
                "x": d.completion,
                "y": d.distance,
                "line": {"width": 1},
                "name": f"demo {d.attempt}",
                "showlegend": False,
                "opacity": 0.7,
            }
        )
        if d.regrasps:
            data.append(
                {
                    "type": "scatter",
                    "mode": "markers",
                    "x": d.regrasps,
                    "y": list(np.interp(d.regrasps, d.completion, d.distance)),
                    "marker": {"size": 4},
                    "showlegend": False,
                    "hoverinfo": "skip",
                }
            )
    return {
        "data": data,
        "layout": _layout(
            f"distance to goal (regrasp entropy mean {reg.mean:.3f})",
            xaxis={"title": {"text": "completion"}, "range": [0, 1]},
            yaxis={"title": {"text": "D / D(start)"}, "rangemode": "tozero"},
            yaxis2={"overlaying": "y", "side": "right", "range": [0, 1], "title": {"text": "regrasp H"}},
            showlegend=False,
        ),
    }


def progress_histogram(manifest: Manifest) -> dict:
    p = manifest.entropy.progress
    e = p.bin_edges
    centers = [(a + b) / 2 for a, b in zip(e[:-1], e[1:])]
    colors = ["#d62728" if c < 0 else "#1f77b4" for c in centers]
    title = "progress per contact segment"
    if p.entropy is not None and p.negative_fraction is not None:
        title += f" (H {p.entropy:.3f}, {p.negative_fraction:.1%} negative)"
    return {
        "data": [{"type": "bar", "x": centers, "y": p.counts, "width": e[1] - e[0], "marker": {"color": colors}}],
        "layout": _layout(
            title, xaxis={"title": {"text": "D(start) − D(end)"}}, yaxis={"title": {"text": "segments"}}, bargap=0
        ),
    }


def example_paths(manifest: Manifest, views: DatasetViews) -> dict:
    """Top view of example demos: executed (solid) against planned (dashed) object paths, the goal
    as a star, framed on the paths and the goal (top_view_axes)."""
    data = []
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
    pts_all = [np.asarray(p)[:, :2] for ex in views.examples for p in (ex.executed, ex.planned) if len(p)]
    g = manifest.goal
    if g:
        pts_all.append(np.asarray([g[:2]], float))
    box = np.concatenate(pts_all) if pts_all else np.zeros((1, 2))
    lo, hi = box.min(0), box.max(0)
    pad = np.maximum(0.08 * (hi - lo).max(), 0.02)
    xaxis, yaxis, transposed = top_view_axes(lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)

    def xy(x, y) -> dict:
        return {"x": y, "y": x} if transposed else {"x": x, "y": y}

    for k, ex in enumerate(views.examples):
        col = palette[k % len(palette)]
        for key, path, dash in (("executed", ex.executed, "solid"), ("planned", ex.planned, "dash")):
            pts = np.asarray(path)
            data.append(
                {
                    "type": "scatter",
                    "mode": "lines",
                    **xy(pts[:, 0].tolist(), pts[:, 1].tolist()),
                    "line": {"color": col, "dash": dash, "width": 1.5},
                    "name": f"demo {ex.demo} {key}",
                }
            )
        data.append(
            {
                "type": "scatter",
                "mode": "markers",
                **xy([ex.executed[0][0]], [ex.executed[0][1]]),
                "marker": {"color": col, "size": 8, "symbol": "circle-open"},
                "showlegend": False,
            }
        )
    if g:
        data.append(
            {
                "type": "scatter",
                "mode": "markers",
                **xy([g[0]], [g[1]]),
                "name": "goal",
                "marker": {"symbol": "star", "size": 14, "color": "black"},
            }
        )
    return {
        "data": data,
        "layout": _layout(
            "example demos, top view (solid executed, dashed planned)",
            xaxis=xaxis,
            yaxis=yaxis,
            legend={"orientation": "h", "y": -0.2},
        ),
    }


def se3_poses(manifest: Manifest) -> bool:
    """Whether the version's object poses are SE(3) [x, y, z, qx, qy, qz, qw] (AllegroHand),
    not planar [x, y, yaw]."""
    return len(manifest.goal) == 7


def up_axes(poses) -> np.ndarray:
    """(n, 3): the world direction of the body z axis of SE(3) poses (quaternions xyzw)."""
    q = np.asarray(poses, float).reshape(-1, 7)[:, 3:7]
    x, y, z, w = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def equal_area(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors on two unit discs by Lambert's azimuthal equal-area projection: the upper
    hemisphere (z >= 0) about +z, the lower about -z, both seen from above (x to the right, y
    up; the lower one through the sphere). Returns (px, py, upper); the equator is the rim."""
    s = np.sqrt(1.0 / (1.0 + np.abs(u[:, 2])))
    return u[:, 0] * s, u[:, 1] * s, u[:, 2] >= 0


def _disc_axes(domain: list[float], anchor: str) -> tuple[dict, dict]:
    hidden = {"range": [-1.12, 1.12], "showgrid": False, "zeroline": False, "showticklabels": False}
    return {**hidden, "domain": domain, "constrain": "domain"}, {**hidden, "scaleanchor": anchor, "constrain": "domain"}


def _markers(
    xs, ys, xaxis: str, yaxis: str, marker: dict, name: str, legend: bool, text: list[str], group: str = "goal"
) -> dict:
    """One scatter trace of points on a hemisphere disc (the orientation view)."""
    return {
        "type": "scatter",
        "mode": "markers",
        "x": [round(float(v), 4) for v in xs],
        "y": [round(float(v), 4) for v in ys],
        "xaxis": xaxis,
        "yaxis": yaxis,
        "marker": marker,
        "name": name,
        "legendgroup": group,
        "showlegend": legend,
        "text": text,
        "hoverinfo": "text",
    }


def orientation_map(manifest: Manifest, end_poses: list | None, note: str = "") -> dict:
    """Where the object's body z axis (the cube's red face) points at each demo's goal (open
    circles) and at its executed end (dots: green a success, red not), on equal-area
    hemispheres (equal_area); a grey line joins a goal to its end, for the first
    MAX_CURVE_DEMOS demos whose two lie on one hemisphere. `end_poses`: each demo's executed end
    pose (None: not read; `note` says why)."""
    demos = manifest.demos
    goals = up_axes([d.goal if d.goal is not None else manifest.goal for d in demos]) if demos else np.zeros((0, 3))
    have = [i for i, p in enumerate(end_poses or []) if p is not None and i < len(demos)]
    ends = up_axes([end_poses[i] for i in have]) if end_poses and have else np.zeros((0, 3))
    gx, gy, gup = equal_area(goals)
    ex, ey, eup = equal_area(ends)
    data: list[dict] = []
    for k, (axes, upper) in enumerate((("x", True), ("x2", False))):
        y_of = "y" if axes == "x" else "y2"
        gi = [i for i in range(len(demos)) if gup[i] == upper]
        ei = [j for j in range(len(have)) if eup[j] == upper]
        lx: list = []
        ly: list = []
        for j in ei:
            i = have[j]
            if i < MAX_CURVE_DEMOS and gup[i] == upper:
                lx += [round(float(gx[i]), 4), round(float(ex[j]), 4), None]
                ly += [round(float(gy[i]), 4), round(float(ey[j]), 4), None]
        if lx:
            data.append(
                {
                    "type": "scatter",
                    "mode": "lines",
                    "x": lx,
                    "y": ly,
                    "xaxis": axes,
                    "yaxis": y_of,
                    "line": {"color": "rgba(128,128,128,0.5)", "width": 1},
                    "hoverinfo": "skip",
                    "showlegend": False,
                }
            )
        data.append(
            _markers(
                gx[gi],
                gy[gi],
                axes,
                y_of,
                {"symbol": "circle-open", "size": 9, "color": "black"},
                "goal",
                k == 0,
                [f"demo {i}: goal" for i in gi],
            )
        )
        data.append(
            _markers(
                ex[ei],
                ey[ei],
                axes,
                y_of,
                {"size": 6, "color": ["#2ca02c" if demos[have[j]].success else "#d62728" for j in ei]},
                "executed end (green: success)",
                k == 0,
                [
                    f"demo {have[j]}: end, {np.degrees(demos[have[j]].orientation_error):.1f} deg from the goal"
                    for j in ei
                ],
                group="end",
            )
        )
    xaxis, yaxis = _disc_axes([0.0, 0.47], "x")
    xaxis2, yaxis2 = _disc_axes([0.53, 1.0], "x2")
    rim = {"type": "circle", "x0": -1, "y0": -1, "x1": 1, "y1": 1, "line": {"color": "gray", "width": 1}}
    labels = [
        {
            "text": text,
            "xref": f"{x} domain",
            "yref": "paper",
            "x": 0.5,
            "y": 1.0,
            "showarrow": False,
            "yanchor": "bottom",
        }
        for x, text in (("x", "z axis up (seen from above)"), ("x2", "z axis down (seen from above, through)"))
    ] + [
        {"text": t, "xref": x, "yref": y, "x": px, "y": py, "showarrow": False, "font": {"size": 10, "color": "gray"}}
        for x, y in (("x", "y"), ("x2", "y2"))
        for t, px, py in (("+x", 1.08, 0.0), ("+y", 0.0, 1.07))
    ]
    title = "object z axis at the goals and the executed ends (equal-area hemispheres)"
    return {
        "data": data,
        "layout": _layout(
            title + (f" ({note})" if note else ""),
            xaxis=xaxis,
            yaxis=yaxis,
            xaxis2=xaxis2,
            yaxis2=yaxis2,
            shapes=[rim, {**rim, "xref": "x2", "yref": "y2"}],
            annotations=labels,
            legend={"orientation": "h", "y": -0.05},
        ),
    }


def orientation_error_histogram(manifest: Manifest, success_orientation: float | None = None) -> dict:
    """The executed ends' orientation errors (degrees) per demo, with the task's success threshold."""
    err = np.degrees([d.orientation_error for d in manifest.demos])
    title = "final orientation error"
    if len(err):
        title += f" (median {np.median(err):.1f}°"
        if success_orientation is not None:
            thr = float(np.degrees(success_orientation))
            title += f", {np.mean(err <= thr):.0%} within {thr:.0f}°"
        title += ")"
    shapes = []
    hi = 1.25 * max([*err, np.degrees(success_orientation or 0.0), 4.0])
    if success_orientation is not None:
        x = round(float(np.degrees(success_orientation)), 3)
        shapes.append(
            {
                "type": "line",
                "x0": x,
                "x1": x,
                "yref": "paper",
                "y0": 0,
                "y1": 1,
                "line": {"dash": "dash", "color": "gray"},
            }
        )
    return {
        "data": [
            {
                "type": "histogram",
                "x": [round(float(e), 3) for e in err],
                "xbins": {"start": 0, "size": 5},
                "marker": {"color": "#1f77b4"},
                "hovertemplate": "%{x} deg: %{y} demos<extra></extra>",
            }
        ],
        "layout": _layout(
            title,
            # Out to past the threshold, so that its line never sits on the edge.
            xaxis={
                "title": {"text": "orientation error at the end (degrees)"},
                "range": [0, float(5 * np.ceil(hi / 5))],
            },
            yaxis={"title": {"text": "demos"}},
            shapes=shapes,
            bargap=0.05,
        ),
    }


def dataset_figures(
    manifest: Manifest,
    views: DatasetViews,
    end_poses: list | None = None,
    end_note: str = "",
    success_orientation: float | None = None,
) -> dict[str, dict]:
    """The figures of a version's page; an SE(3) version (se3_poses) adds its orientations
    (orientation_map of `end_poses`, each demo's executed end pose, and the error histogram)."""
    ent = manifest.entropy
    figs = {
        "velocity_linear": entropy_heatmap(ent.velocity_linear, "linear velocity-direction entropy"),
        "velocity_angular": entropy_heatmap(ent.velocity_angular, "angular velocity-direction entropy"),
        "distance": distance_curves(manifest, views),
        "progress": progress_histogram(manifest),
        "examples": example_paths(manifest, views),
    }
    if se3_poses(manifest):
        figs["orientations"] = orientation_map(manifest, end_poses, end_note)
        figs["orientation_error"] = orientation_error_histogram(manifest, success_orientation)
    return figs
